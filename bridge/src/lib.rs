//! totflow bridge: sources, the rate scheduler, MAVLink and transports around
//! [`totflow_core`]. Not built yet: see issue 4. For now the crate only
//! re-exports the core so the workspace layout is in place.

pub use totflow_core as core;
