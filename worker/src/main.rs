//! `worker --coordinator http://HOST:PORT [--threads N] [--name NAME]`.

fn main() -> std::process::ExitCode {
    farm_worker::cli::main()
}
