//! The `totflow-hil` harness binary.
fn main() -> std::process::ExitCode {
    totflow_hil::cli::main()
}
