//! `coordinator --http ADDR --grpc ADDR --data-dir DIR [--local-workers N]`.

fn main() -> std::process::ExitCode {
    farm_coordinator::cli::main()
}
