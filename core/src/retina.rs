//! Retina geometry: pixels and local motion sensors (spec
//! `retina-and-algorithms.md`).

/// Number of Michaelis–Menten pixels (two rows of six) — paper §2.
pub const N_PIXELS: usize = 12;
/// Number of local motion sensors (two rows of five adjacent pairs) — paper §3, Fig. 2.
pub const N_LMS: usize = 10;
/// Number of LMSs with the diagonal pairs of the hexagonal lattice (`two-axis.md`, `--lms hex`):
/// the 10 row LMSs, `L10..L15` at 120° and `L16..L20` at 60° from the rows.
pub const N_LMS_HEX: usize = 21;

/// Which LMSs an estimator runs (`two-axis.md`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LmsSet {
    /// The paper's 10 row LMSs. \[D\]
    #[default]
    Rows,
    /// The rows and the 11 diagonal pairs: time of travel along three directions.
    Hex,
}

impl LmsSet {
    /// How many LMSs it has.
    pub const fn count(self) -> usize {
        match self {
            LmsSet::Rows => N_LMS,
            LmsSet::Hex => N_LMS_HEX,
        }
    }

    /// How many directions its LMSs point in (numbered as [`lms_direction`]).
    pub const fn directions(self) -> usize {
        match self {
            LmsSet::Rows => 1,
            LmsSet::Hex => 3,
        }
    }

    /// The name on the command line and in TOML (`rows`, `hex`).
    pub const fn as_str(self) -> &'static str {
        match self {
            LmsSet::Rows => "rows",
            LmsSet::Hex => "hex",
        }
    }

    /// Parses [`LmsSet::as_str`]'s names.
    pub fn parse(s: &str) -> Option<LmsSet> {
        match s {
            "rows" => Some(LmsSet::Rows),
            "hex" => Some(LmsSet::Hex),
            _ => None,
        }
    }
}

/// The two pixels of LMS `lms` (0..21, `two-axis.md`): `L0..L4` = (p0,p1)…(p4,p5), `L5..L9` =
/// (p6,p7)…(p10,p11) — the first pixel is the lower-index one; `L10..L15` = (p6+j, pj) and
/// `L16..L20` = (p6+j, pj+1), the row-B pixel first. Positive OF means the first pixel sees a
/// contrast first. Every pair is Δφ apart. Beyond 20: `L20`'s.
pub const fn lms_pixels(lms: usize) -> (usize, usize) {
    if lms < N_LMS {
        let row = lms / 5;
        let k = row * 6 + lms % 5;
        (k, k + 1)
    } else if lms < 16 {
        let j = lms - 10;
        (6 + j, j)
    } else if lms < N_LMS_HEX {
        let j = lms - 16;
        (6 + j, j + 1)
    } else {
        (10, 5)
    }
}

/// Direction of LMS `lms` from its first pixel to its second, degrees from the retina's x axis
/// towards its y axis (`two-axis.md`): 0 (rows), 120 (`L10..L15`) or 60 (`L16..L20`).
pub const fn lms_direction_deg(lms: usize) -> f64 {
    match lms_direction(lms) {
        0 => 0.0,
        1 => 120.0,
        _ => 60.0,
    }
}

/// Which direction LMS `lms` belongs to: 0 the rows, 1 the 120° pairs, 2 the 60° pairs.
pub const fn lms_direction(lms: usize) -> usize {
    if lms < N_LMS {
        0
    } else if lms < 16 {
        1
    } else {
        2
    }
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

    /// Pixel position in the retina frame (`two-axis.md`), degrees.
    fn pos(k: usize, dphi: f64) -> (f64, f64) {
        let y = if k < 6 {
            0.0
        } else {
            -dphi * 3f64.sqrt() / 2.0
        };
        (pixel_x_deg(k, dphi), y)
    }

    #[test]
    fn every_lms_is_a_neighbour_pair_along_its_direction() {
        let dphi = 4.3;
        assert_eq!(lms_pixels(10), (6, 0));
        assert_eq!(lms_pixels(15), (11, 5));
        assert_eq!(lms_pixels(16), (6, 1));
        assert_eq!(lms_pixels(20), (10, 5));
        for l in 0..N_LMS_HEX {
            let (a, b) = lms_pixels(l);
            let ((xa, ya), (xb, yb)) = (pos(a, dphi), pos(b, dphi));
            let (dx, dy) = (xb - xa, yb - ya);
            assert!(
                ((dx * dx + dy * dy).sqrt() - dphi).abs() < 1e-9,
                "L{l}: Δφ apart"
            );
            let dir = dy.atan2(dx).to_degrees();
            assert!((dir - lms_direction_deg(l)).abs() < 1e-9, "L{l}: {dir}°");
        }
        assert_eq!((0..N_LMS_HEX).filter(|&l| lms_direction(l) == 1).count(), 6);
        assert_eq!((0..N_LMS_HEX).filter(|&l| lms_direction(l) == 2).count(), 5);
        assert_eq!(LmsSet::parse("hex"), Some(LmsSet::Hex));
        assert_eq!(LmsSet::parse("diag"), None);
        assert_eq!(LmsSet::Hex.count(), N_LMS_HEX);
    }
}
