//! `totflow-firmware`: on a Cortex-M target the firmware itself ([`mcu`]); on the host the tools
//! around it (`gen`, `run`, `qemu`, `bench`; `totflow-firmware --help`).
#![cfg_attr(target_os = "none", no_std, no_main)]

#[cfg(target_os = "none")]
mod mcu;

#[cfg(not(target_os = "none"))]
fn main() -> std::process::ExitCode {
    totflow_firmware::host::cli(std::env::args().skip(1).collect())
}
