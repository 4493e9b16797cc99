//! The `totflow` bridge binary.
fn main() -> std::process::ExitCode {
    totflow_bridge::cli::main()
}
