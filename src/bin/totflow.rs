//! The `totflow` bridge binary.
fn main() {
    totflow_bridge::cli::main();
}
