//! Twin of the `worker` binary for process-level tests.

fn main() -> std::process::ExitCode {
    farm_worker::cli::main()
}
