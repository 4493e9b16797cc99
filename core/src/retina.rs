//! Retina geometry: pixels and local motion sensors (spec
//! `retina-and-algorithms.md`).

/// Number of Michaelis–Menten pixels (two rows of six) — paper §2.
pub const N_PIXELS: usize = 12;
/// Number of local motion sensors (two rows of five adjacent pairs) — paper §3, Fig. 2.
pub const N_LMS: usize = 10;

/// The two pixels of LMS `lms` (0..10): `L0..L4` = (p0,p1)…(p4,p5), `L5..L9` =
/// (p6,p7)…(p10,p11). The first pixel is the lower-index one: positive OF
/// means it sees a contrast first.
pub const fn lms_pixels(lms: usize) -> (usize, usize) {
    let row = lms / 5;
    let k = row * 6 + lms % 5;
    (k, k + 1)
}

/// Angular position of pixel `k` along the sensor x axis, in degrees, for an
/// inter-pixel angle `delta_phi_deg` (row B is offset by half a pixel).
pub fn pixel_x_deg(k: usize, delta_phi_deg: f64) -> f64 {
    if k < 6 {
        k as f64 * delta_phi_deg
    } else {
        (k - 6) as f64 * delta_phi_deg + delta_phi_deg / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn lms_layout_matches_spec() {
        assert_eq!(lms_pixels(0), (0, 1));
        assert_eq!(lms_pixels(4), (4, 5));
        assert_eq!(lms_pixels(5), (6, 7));
        assert_eq!(lms_pixels(9), (10, 11));
        assert_eq!(pixel_x_deg(7, 4.3), 4.3 + 2.15);
    }
}
