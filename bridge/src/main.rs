fn main() {
    eprintln!(
        "totflow {}: the bridge is not implemented yet (issue 4); \
         the estimator core is in totflow-core",
        env!("CARGO_PKG_VERSION")
    );
    std::process::exit(2);
}
