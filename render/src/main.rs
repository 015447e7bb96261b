//! `render`: renders a scene locally with farm-core and writes EXR/PNG, or
//! has a farm render it (`--farm URL`) — the same bits either way.
//!
//! Exit codes: 0 success, 2 bad arguments (clap), 3 scene could not be
//! loaded or is invalid, 4 invalid settings, 5 output could not be written,
//! 6 the farm refused or failed the job (or could not be reached).

mod farm;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use farm_core::import::ImportLimits;
use farm_core::output::{exr, png};
use farm_core::scene::{BUILTIN_NAMES, content_hash};
use farm_core::{
    ImageJob, IntegratorKind, Limits, RectLightSampling, RenderSettings, Scene, SceneDesc,
};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser, Debug)]
#[command(
    name = "render",
    version,
    about = "Render a scene with the farm's path tracer"
)]
struct Args {
    /// A built-in scene (cornell-box, cornell-seed, furnace) or a scene file (.json, .obj, .gltf, .glb, .usda, .usdc, .usdz) or a .zip bundle holding one.
    #[arg(long, default_value = "cornell-box")]
    scene: String,
    #[arg(long, default_value_t = 256)]
    width: u32,
    #[arg(long, default_value_t = 256)]
    height: u32,
    /// Samples per pixel.
    #[arg(long, default_value_t = 64)]
    spp: u32,
    /// Path segments from the camera (Mitsuba's convention: 2 = direct light only).
    #[arg(long, default_value_t = 8)]
    max_depth: u32,
    /// Scattering events before Russian roulette may end a path.
    #[arg(long, default_value_t = 5)]
    rr_depth: u32,
    /// direct, path-bsdf, path-nee or path.
    #[arg(long, default_value = "path")]
    integrator: IntegratorKind,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// How rectangle lights are sampled: solid-angle or area.
    #[arg(long, default_value = "solid-angle", value_parser = parse_rect)]
    rect_light_sampling: RectLightSampling,
    /// Output EXR file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write a tonemapped PNG preview.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Exposure of the PNG preview in stops.
    #[arg(long, default_value_t = 0.0)]
    exposure: f32,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Tile edge in pixels (the farm's tile grid).
    #[arg(long, default_value_t = 64)]
    tile: u32,
    /// Samples per pass (the farm's pass grid); default: all samples in one pass.
    #[arg(long)]
    pass_spp: Option<u32>,
    /// Write the scene as JSON to this file and exit.
    #[arg(long)]
    export_scene: Option<PathBuf>,
    /// Render on a farm: the coordinator's HTTP URL, e.g. http://127.0.0.1:8080.
    #[arg(long)]
    farm: Option<String>,
    /// With --farm: extend this job instead of submitting a new one.
    #[arg(long, requires = "farm", requires = "add_spp")]
    extend: Option<String>,
    /// With --extend: samples per pixel to add.
    #[arg(long, requires = "extend")]
    add_spp: Option<u32>,
    /// With --farm: the tenant's bearer token, for a farm that requires one.
    #[arg(long, env = "FARM_TOKEN", hide_env_values = true, requires = "farm")]
    token: Option<String>,
}

fn parse_rect(s: &str) -> Result<RectLightSampling, String> {
    match s {
        "solid-angle" => Ok(RectLightSampling::SolidAngle),
        "area" => Ok(RectLightSampling::Area),
        _ => Err(format!("`{s}`: expected solid-angle or area")),
    }
}

enum Failure {
    Scene(String),
    Settings(String),
    Output(String),
    Farm(String),
}

/// The scene and the bytes that stand for it: what the EXR's scene hash
/// covers and what `--farm` uploads (the file itself, or a zip bundle of it
/// and the files it references, which the farm loads identically).
fn load_scene(name: &str) -> Result<(SceneDesc, Vec<u8>), Failure> {
    if let Some(desc) = SceneDesc::builtin(name) {
        let bytes = desc.to_json();
        return Ok((desc, bytes));
    }
    let path = Path::new(name);
    if let Err(e) = std::fs::metadata(path) {
        return Err(Failure::Scene(format!(
            "cannot read scene file `{name}`: {e} (built-in scenes: {})",
            BUILTIN_NAMES.join(", ")
        )));
    }
    // References resolve next to the scene file only (checked by the
    // loader), on an import thread: its stack is sized for the deepest
    // nesting the limits allow, which the main thread's need not be.
    let path = path.to_path_buf();
    let loaded = farm_core::import::import_thread("scene-import")
        .spawn(move || farm_core::import::load_file(&path, &ImportLimits::default()))
        .map_err(|e| Failure::Scene(format!("cannot start the import thread: {e}")))?
        .join()
        .map_err(|_| Failure::Scene(format!("the importer failed on `{name}`")))?
        .map_err(|e| Failure::Scene(e.to_string()))?;
    Ok((loaded.desc, loaded.upload))
}

fn run(args: Args) -> Result<(), Failure> {
    let (desc, bytes) = load_scene(&args.scene)?;
    if let Some(path) = &args.export_scene {
        std::fs::write(path, desc.to_json())
            .map_err(|e| Failure::Output(format!("cannot write {}: {e}", path.display())))?;
        eprintln!("wrote {}", path.display());
        return Ok(());
    }
    let settings = RenderSettings {
        width: args.width,
        height: args.height,
        max_depth: args.max_depth,
        rr_depth: args.rr_depth,
        integrator: args.integrator,
        seed: args.seed,
        rect_light_sampling: args.rect_light_sampling,
        camera: None,
    };
    settings
        .validate(&Limits::default())
        .map_err(|e| Failure::Settings(e.to_string()))?;
    if args.spp == 0 || args.tile == 0 || args.pass_spp == Some(0) {
        return Err(Failure::Settings(
            "spp, tile and pass-spp must be at least 1".into(),
        ));
    }
    if let Some(url) = &args.farm {
        return run_on_farm(&args, url, &settings, bytes);
    }
    if let Some(threads) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build_global()
            .map_err(|e| Failure::Settings(format!("thread pool: {e}")))?;
    }
    let build_start = Instant::now();
    let scene = Scene::build(&desc).map_err(|e| Failure::Scene(e.to_string()))?;
    let build_time = build_start.elapsed();

    let job = ImageJob {
        spp: args.spp,
        pass_spp: args.pass_spp.unwrap_or(args.spp),
        tile_size: args.tile,
    };
    let bar = if std::io::stderr().is_terminal() {
        let bar =
            ProgressBar::new(settings.width as u64 * settings.height as u64 * args.spp as u64);
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {percent:>3}% {elapsed_precise} eta {eta}")
                .expect("valid template"),
        );
        bar
    } else {
        ProgressBar::hidden()
    };
    let start = Instant::now();
    let (sums, stats) =
        farm_core::render_image(&scene, &settings, &job, &|done, _| bar.set_position(done));
    let secs = start.elapsed().as_secs_f64();
    bar.finish_and_clear();

    let meta = exr::ExrMetadata {
        spp: args.spp,
        seed: args.seed,
        integrator: args.integrator.to_string(),
        max_depth: args.max_depth,
        scene_hash: content_hash(&bytes),
        renderers: vec![farm_core::RENDERER.to_string()],
    };
    if let Some(out) = &args.out {
        exr::write(out, &sums, &meta).map_err(|e| Failure::Output(e.to_string()))?;
    }
    if let Some(out) = &args.png {
        png::write(out, &sums, args.exposure).map_err(|e| Failure::Output(e.to_string()))?;
    }
    println!(
        "{} {}x{} {} spp {}: {:.3} s, {:.3} M samples/s, {:.3} M rays/s (scene build {:.1} ms, {} threads, noise {:.4})",
        args.scene,
        settings.width,
        settings.height,
        args.spp,
        settings.integrator,
        secs,
        stats.samples as f64 / secs / 1e6,
        stats.rays as f64 / secs / 1e6,
        build_time.as_secs_f64() * 1e3,
        rayon::current_num_threads(),
        sums.mean_relative_error(),
    );
    Ok(())
}

fn run_on_farm(
    args: &Args,
    url: &str,
    settings: &RenderSettings,
    scene_bytes: Vec<u8>,
) -> Result<(), Failure> {
    let builtin = SceneDesc::builtin(&args.scene).is_some();
    let mut job = serde_json::json!({
        "scene": if builtin { args.scene.clone() } else { String::new() },
        "width": settings.width,
        "height": settings.height,
        "spp": args.spp,
        "max_depth": settings.max_depth,
        "rr_depth": settings.rr_depth,
        "integrator": settings.integrator.name(),
        "rect_light_sampling": match settings.rect_light_sampling {
            RectLightSampling::SolidAngle => "solid-angle",
            RectLightSampling::Area => "area",
        },
        "seed": settings.seed,
        "tile_size": args.tile,
    });
    if let Some(pass) = args.pass_spp {
        job["pass_spp"] = pass.into();
    }
    let request = farm::FarmRequest {
        url: url.to_string(),
        extend: args.extend.clone().zip(args.add_spp),
        job,
        scene_file: (!builtin).then_some(scene_bytes),
        scene_name: (!builtin)
            .then(|| {
                Path::new(&args.scene)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
            })
            .flatten(),
        out: args.out.clone(),
        png: args.png.clone(),
        show_progress: std::io::stderr().is_terminal(),
        token: args.token.clone(),
    };
    let start = Instant::now();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Failure::Farm(format!("cannot start the HTTP client: {e}")))?;
    let job = runtime
        .block_on(farm::run(request))
        .map_err(|e| Failure::Farm(e.0))?;
    // The rate this command saw end to end (upload, queueing, rendering,
    // download) for the samples it asked for; the job's own
    // `samples_per_second` is a recent rate, zero some seconds after it ends.
    let secs = start.elapsed().as_secs_f64();
    let pixels = job["width"].as_u64().unwrap_or(0) * job["height"].as_u64().unwrap_or(0);
    let asked = match args.add_spp {
        Some(add) if args.extend.is_some() => add as u64,
        _ => job["spp"].as_u64().unwrap_or(0),
    };
    println!(
        "job {} on {url}: {} spp, {secs:.3} s, {:.3} M samples/s end to end (noise {:.4})",
        job["id"].as_str().unwrap_or("?"),
        job["spp_reached"],
        (asked * pixels) as f64 / secs / 1e6,
        job["noise"].as_f64().unwrap_or(0.0),
    );
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            let (code, msg) = match f {
                Failure::Scene(m) => (3, m),
                Failure::Settings(m) => (4, m),
                Failure::Output(m) => (5, m),
                Failure::Farm(m) => (6, m),
            };
            eprintln!("render: error: {msg}");
            ExitCode::from(code)
        }
    }
}
