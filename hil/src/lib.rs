//! totflow-hil: the world outside the sensor (simulated retina, virtual
//! sensor board, stream checker). Being built under issue 3.
