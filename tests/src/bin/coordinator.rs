//! Twin of the `coordinator` binary for process-level tests.

fn main() -> std::process::ExitCode {
    farm_coordinator::cli::main()
}
