//! OpenEXR output. Part 0, `beauty`, holds the mean radiance as f32 `R`,
//! `G`, `B` (what every viewer shows); part 1, `noise`, holds `variance`
//! (of the pixel's mean luminance, σ²/n) and `samples` (sample count).
//! Render metadata travel in part 0's header as one `renderSettings`
//! attribute (a text vector of `key=value` entries). One attribute, not
//! five: the exr crate keeps custom attributes in a `HashMap` and writes
//! them in its random iteration order, and the same image must always be
//! the same bytes.

use std::collections::BTreeMap;
use std::io::Cursor;

use ::exr::prelude::*;
use std::result::Result;

use super::OutputError;
use crate::accum::TileSums;

/// Name of the header attribute holding [`ExrMetadata`].
pub const SETTINGS_ATTRIBUTE: &str = "renderSettings";

/// Header attributes written with every image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExrMetadata {
    pub spp: u32,
    pub seed: u64,
    pub integrator: String,
    pub max_depth: u32,
    pub scene_hash: String,
    /// The renderer builds whose samples the image holds
    /// ([`RENDERER`](crate::RENDERER) names them); more than one if a farm
    /// of another build resumed the job, none if that is unknown. Written
    /// as one `renderers` entry, the builds separated by `"; "`.
    pub renderers: Vec<String>,
}

/// An EXR read back: what the tests compare.
#[derive(Clone, Debug, PartialEq)]
pub struct ExrImage {
    pub width: usize,
    pub height: usize,
    /// Row-major interleaved RGB of the beauty part.
    pub rgb: Vec<f32>,
    /// Per-pixel variance of the mean luminance, when present.
    pub variance: Option<Vec<f32>>,
    /// Per-pixel sample counts, when present.
    pub samples: Option<Vec<f32>>,
    /// The beauty part's custom attributes as text; the entries of
    /// [`SETTINGS_ATTRIBUTE`] appear under their own keys (`spp`, `seed`, …).
    pub attributes: BTreeMap<String, String>,
}

/// Encodes an image (full-image sums) as EXR bytes.
pub fn encode(sums: &TileSums, meta: &ExrMetadata) -> Result<Vec<u8>, OutputError> {
    let rect = sums.rect();
    let size = (rect.width() as usize, rect.height() as usize);
    let n = rect.pixel_count();
    let (mut r, mut g, mut b) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let mut variance = Vec::with_capacity(n);
    let mut samples = Vec::with_capacity(n);
    for p in sums.pixels() {
        let m = p.mean();
        r.push(m[0]);
        g.push(m[1]);
        b.push(m[2]);
        let se = p.standard_error();
        variance.push((se * se) as f32);
        samples.push(p.count as f32);
    }
    let mut beauty_attrs = LayerAttributes::named("beauty");
    beauty_attrs.software_name = Some(Text::from("farm-core"));
    let mut settings = vec![
        format!("spp={}", meta.spp),
        format!("seed={}", meta.seed),
        format!("integrator={}", meta.integrator),
        format!("maxDepth={}", meta.max_depth),
        format!("sceneHash={}", meta.scene_hash),
    ];
    if !meta.renderers.is_empty() {
        settings.push(format!("renderers={}", meta.renderers.join("; ")));
    }
    beauty_attrs.other.insert(
        Text::from(SETTINGS_ATTRIBUTE),
        AttributeValue::TextVector(settings.iter().map(|s| Text::from(s.as_str())).collect()),
    );
    let beauty = Layer::new(
        size,
        beauty_attrs,
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(vec![
            AnyChannel::new("R", FlatSamples::F32(r)),
            AnyChannel::new("G", FlatSamples::F32(g)),
            AnyChannel::new("B", FlatSamples::F32(b)),
        ])),
    );
    let noise = Layer::new(
        size,
        LayerAttributes::named("noise"),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(vec![
            AnyChannel::new("variance", FlatSamples::F32(variance)),
            AnyChannel::new("samples", FlatSamples::F32(samples)),
        ])),
    );
    let image = Image::from_layers(
        ImageAttributes::new(IntegerBounds::from_dimensions(size)),
        vec![beauty, noise],
    );
    let mut out = Cursor::new(Vec::new());
    image
        .write()
        .to_buffered(&mut out)
        .map_err(|e| OutputError::Exr(e.to_string()))?;
    Ok(out.into_inner())
}

/// Writes [`encode`]'s bytes to `path`.
pub fn write(
    path: &std::path::Path,
    sums: &TileSums,
    meta: &ExrMetadata,
) -> Result<(), OutputError> {
    let bytes = encode(sums, meta)?;
    std::fs::write(path, bytes).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Reads an EXR written by [`encode`] (or any EXR whose first part has R, G, B).
pub fn decode(bytes: &[u8]) -> Result<ExrImage, OutputError> {
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| OutputError::Exr(e.to_string()))?;
    let first = image
        .layer_data
        .first()
        .ok_or_else(|| OutputError::Exr("file has no layers".into()))?;
    let channel = |layer: &Layer<AnyChannels<FlatSamples>>, name: &str| -> Option<Vec<f32>> {
        layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.eq(name))
            .map(|c| c.sample_data.values_as_f32().collect())
    };
    let (width, height) = (first.size.0, first.size.1);
    let missing = |c: &str| OutputError::Exr(format!("first part has no `{c}` channel"));
    let r = channel(first, "R").ok_or_else(|| missing("R"))?;
    let g = channel(first, "G").ok_or_else(|| missing("G"))?;
    let b = channel(first, "B").ok_or_else(|| missing("B"))?;
    let rgb = (0..width * height)
        .flat_map(|i| [r[i], g[i], b[i]])
        .collect();
    let noise = image
        .layer_data
        .iter()
        .find(|l| l.attributes.layer_name == Some(Text::from("noise")));
    let mut attributes = BTreeMap::new();
    for (k, v) in &first.attributes.other {
        match v {
            AttributeValue::TextVector(entries) if k.eq(SETTINGS_ATTRIBUTE) => {
                for e in entries {
                    let e = e.to_string();
                    if let Some((key, value)) = e.split_once('=') {
                        attributes.insert(key.to_string(), value.to_string());
                    }
                }
            }
            AttributeValue::Text(t) => {
                attributes.insert(k.to_string(), t.to_string());
            }
            other => {
                attributes.insert(k.to_string(), format!("{other:?}"));
            }
        }
    }
    Ok(ExrImage {
        width,
        height,
        rgb,
        variance: noise.and_then(|l| channel(l, "variance")),
        samples: noise.and_then(|l| channel(l, "samples")),
        attributes,
    })
}

/// Reads an EXR file.
pub fn read_file(path: &std::path::Path) -> Result<ExrImage, OutputError> {
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })?;
    decode(&bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accum::{SampleRange, TileRect};
    use crate::render::render_tile;
    use crate::scene::{Scene, SceneDesc};
    use crate::settings::RenderSettings;

    #[test]
    fn exr_round_trips_beauty_bits_noise_and_metadata() {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        let settings = RenderSettings::new(16, 12);
        let sums = render_tile(
            &scene,
            &settings,
            TileRect::full(16, 12).unwrap(),
            SampleRange::new(0, 4).unwrap(),
        );
        let meta = ExrMetadata {
            spp: 4,
            seed: 0,
            integrator: "path".into(),
            max_depth: 8,
            scene_hash: "abc".into(),
            renderers: vec![crate::RENDERER.to_string()],
        };
        let back = decode(&encode(&sums, &meta).unwrap()).unwrap();
        assert_eq!((back.width, back.height), (16, 12));
        let want: Vec<u32> = sums.mean_rgb().iter().map(|v| v.to_bits()).collect();
        let got: Vec<u32> = back.rgb.iter().map(|v| v.to_bits()).collect();
        assert_eq!(want, got);
        assert!(back.samples.unwrap().iter().all(|&s| s == 4.0));
        assert_eq!(back.variance.unwrap().len(), 16 * 12);
        assert_eq!(back.attributes["integrator"], "path");
        assert_eq!(back.attributes["spp"], "4");
        assert_eq!(back.attributes["sceneHash"], "abc");
        assert_eq!(back.attributes["renderers"], crate::RENDERER);
        assert_eq!(
            encode(&sums, &meta).unwrap(),
            encode(&sums, &meta).unwrap(),
            "same image, same bytes"
        );
    }
}
