//! Runs fuzz inputs outside AFL: `reproduce TARGET FILE...` loads each as
//! the target does and prints the outcome, its time, or the panic with a
//! backtrace (`RUST_BACKTRACE=1`); `reproduce TARGET --materialise IN OUT`
//! writes the bytes `import::load` receives for IN, which is what a
//! regression file holds.

use std::time::Instant;

use farm_fuzz::{Target, load_and_build, materialise};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(target) = args.first().and_then(|n| Target::from_name(n)) else {
        eprintln!("usage: reproduce TARGET FILE... | reproduce TARGET --materialise IN OUT");
        std::process::exit(2);
    };
    if args.get(1).map(String::as_str) == Some("--materialise") {
        let [_, _, input, output] = args.as_slice() else {
            eprintln!("usage: reproduce TARGET --materialise IN OUT");
            std::process::exit(2);
        };
        let data = std::fs::read(input).expect("read the input");
        let Some(upload) = materialise(target, &data) else {
            eprintln!("{input} is not an input of target {}", target.name());
            std::process::exit(1);
        };
        std::fs::write(output, upload).expect("write the upload");
        return;
    }
    for path in &args[1..] {
        let data = std::fs::read(path).expect("read the input");
        let Some(upload) = materialise(target, &data) else {
            println!("{path}: not an input of target {}", target.name());
            continue;
        };
        let start = Instant::now();
        let outcome = std::thread::Builder::new()
            .stack_size(farm_fuzz::IMPORT_STACK_BYTES)
            .spawn(move || load_and_build(&upload))
            .unwrap()
            .join();
        let took = start.elapsed();
        match outcome {
            Ok(Ok(what)) => println!("{path}: ok in {took:.2?}: {what}"),
            Ok(Err(e)) => println!("{path}: error in {took:.2?}: {e}"),
            Err(_) => println!("{path}: PANIC after {took:.2?}"),
        }
    }
}
