//! The AFL++ harness: `fuzz_target TARGET` runs one target of
//! [`farm_fuzz::Target`] in AFL's persistent mode (see `fuzz/run.sh`).

fn main() {
    let name = std::env::args().nth(1).unwrap_or_default();
    let Some(target) = farm_fuzz::Target::from_name(&name) else {
        let names: Vec<&str> = farm_fuzz::Target::ALL.iter().map(|t| t.name()).collect();
        eprintln!("usage: fuzz_target TARGET   (one of: {})", names.join(", "));
        std::process::exit(2);
    };
    // `fuzz!` installs a panic hook that aborts, so a panic is a crash for
    // AFL even where `load` would catch it.
    afl::fuzz!(|data: &[u8]| {
        farm_fuzz::run(target, data);
    });
}
