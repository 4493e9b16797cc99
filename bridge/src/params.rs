//! The run-time settings as MAVLink parameters (the parameter microservice's table), and the
//! file that keeps the ones set over MAVLink across restarts (`--params FILE`).
//!
//! Names are fixed by `cli.md` (ground stations and scripts rely on them):
//!
//! | name | type | range | meaning |
//! |---|---|---|---|
//! | `TF_RATE` | REAL32 | 1…1000 | Hz of each flow message (what `--rate` sets) |
//! | `TF_MIN_QUAL` | INT32 | 0…255 | lowest fused quality sent as valid (`--min-quality`) |
//! | `TF_METHOD` | INT32 | 0…2 | 0 threshold, 1 xcorr, 2 hybrid (`--method`) |
//! | `TF_MSGS` | INT32 | 1…7 | messages sent, bits: 1 OPTICAL_FLOW, 2 OPTICAL_FLOW_RAD, 4 HEARTBEAT; at least one flow bit (`--messages`) |
//! | `TF_YAW1`, `TF_YAW2`, … | REAL32 | −360…360 | mount yaw of retina 1, 2, … in degrees (`--mount-yaw`) |
//!
//! Values travel as the float of `PARAM_VALUE.param_value`; integers are C-cast (the value
//! itself as a float, as ArduPilot and MAVProxy do), not byte-wise. An integer parameter set to a
//! non-integral value, or any value out of range or not finite, is refused.
//!
//! The file (TOML, `NAME = value`) holds only parameters set over MAVLink: they override the
//! command line and the configuration file at start (a setting made from the ground station
//! survives a restart; one never made there stays the command line's). It is written atomically
//! (a temporary file beside it, fsync, rename). A file that cannot be parsed is reported, its
//! values are not used, and it is kept as `FILE.corrupt` when the next write replaces it; a
//! value out of range or a name we do not have is reported and skipped.

use std::io::Write;
use std::path::{Path, PathBuf};

use totflow_core::Method;

/// How a parameter's value travels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamType {
    /// MAV_PARAM_TYPE_REAL32 (9).
    Real32,
    /// MAV_PARAM_TYPE_INT32 (6), C-cast.
    Int32,
}

/// Which setting a parameter is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Setting {
    /// `TF_RATE`.
    Rate,
    /// `TF_MIN_QUAL`.
    MinQuality,
    /// `TF_METHOD`.
    Method,
    /// `TF_MSGS`.
    Messages,
    /// `TF_YAW<i+1>`: retina `i`.
    MountYaw(usize),
}

/// One parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    /// Its name (≤ 16 characters).
    pub name: String,
    /// The setting it is.
    pub setting: Setting,
    /// Its type.
    pub ty: ParamType,
    /// Lowest value.
    pub min: f64,
    /// Highest value.
    pub max: f64,
    /// Current value.
    pub value: f64,
    /// Set over MAVLink (or restored from the file): kept in the file.
    pub persisted: bool,
}

/// The settings at start, before the file.
#[derive(Clone, Debug, PartialEq)]
pub struct Initial {
    /// `--rate`.
    pub rate_hz: f64,
    /// `--min-quality`.
    pub min_quality: u8,
    /// `--method`.
    pub method: Method,
    /// `--messages` as `TF_MSGS` bits.
    pub messages: u8,
    /// `--mount-yaw`, one per retina.
    pub mount_yaws_deg: Vec<f64>,
}

/// `TF_METHOD`'s value of a method.
pub fn method_code(m: Method) -> f64 {
    match m {
        Method::Threshold => 0.0,
        Method::Xcorr => 1.0,
        Method::Hybrid => 2.0,
    }
}

/// The method of a `TF_METHOD` value.
pub fn method_of_code(v: f64) -> Method {
    match v as i64 {
        0 => Method::Threshold,
        1 => Method::Xcorr,
        _ => Method::Hybrid,
    }
}

/// `TF_MSGS` bits.
pub const MSG_FLOW: u8 = 1;
/// `TF_MSGS` bits.
pub const MSG_FLOW_RAD: u8 = 2;
/// `TF_MSGS` bits.
pub const MSG_HEARTBEAT: u8 = 4;

/// Why a value is refused.
pub type Refusal = &'static str;

/// The parameter table.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    list: Vec<Param>,
}

impl Params {
    /// The table with the starting values.
    pub fn new(init: &Initial) -> Params {
        let p = |name: &str, setting, ty, min, max, value| Param {
            name: name.to_string(),
            setting,
            ty,
            min,
            max,
            value,
            persisted: false,
        };
        let mut list = vec![
            p(
                "TF_RATE",
                Setting::Rate,
                ParamType::Real32,
                crate::peripheral::MIN_RATE_HZ,
                crate::peripheral::MAX_RATE_HZ,
                init.rate_hz,
            ),
            p(
                "TF_MIN_QUAL",
                Setting::MinQuality,
                ParamType::Int32,
                0.0,
                255.0,
                f64::from(init.min_quality),
            ),
            p(
                "TF_METHOD",
                Setting::Method,
                ParamType::Int32,
                0.0,
                2.0,
                method_code(init.method),
            ),
            p(
                "TF_MSGS",
                Setting::Messages,
                ParamType::Int32,
                1.0,
                7.0,
                f64::from(init.messages),
            ),
        ];
        for (i, &y) in init.mount_yaws_deg.iter().enumerate() {
            list.push(p(
                &format!("TF_YAW{}", i + 1),
                Setting::MountYaw(i),
                ParamType::Real32,
                -360.0,
                360.0,
                y,
            ));
        }
        Params { list }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.list.len()
    }

    /// Whether there are none (never: the table always has the four fixed ones).
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    /// Parameter `i`.
    pub fn get(&self, i: usize) -> Option<&Param> {
        self.list.get(i)
    }

    /// The index of the parameter named `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.list.iter().position(|p| p.name == name)
    }

    /// The current value of a setting.
    pub fn value(&self, s: Setting) -> Option<f64> {
        self.list.iter().find(|p| p.setting == s).map(|p| p.value)
    }

    /// The name of a setting's parameter.
    pub fn name_of(&self, s: Setting) -> String {
        self.list
            .iter()
            .find(|p| p.setting == s)
            .map_or_else(|| format!("{s:?}"), |p| p.name.clone())
    }

    /// Checks `v` for parameter `i` without setting it.
    pub fn check(&self, i: usize, v: f64) -> Result<(), Refusal> {
        let p = self.list.get(i).ok_or("no such parameter")?;
        if !v.is_finite() {
            return Err("not a finite number");
        }
        if v < p.min || v > p.max {
            return Err("out of range");
        }
        if p.ty == ParamType::Int32 && v.fract() != 0.0 {
            return Err("not an integer");
        }
        if p.setting == Setting::Messages && (v as u8) & (MSG_FLOW | MSG_FLOW_RAD) == 0 {
            return Err("no flow message selected (bit 1 or 2)");
        }
        Ok(())
    }

    /// Sets parameter `i` to `v` when valid (marking it persisted); the setting changed.
    pub fn set(&mut self, i: usize, v: f64) -> Result<Setting, Refusal> {
        self.check(i, v)?;
        let p = &mut self.list[i];
        p.value = v;
        p.persisted = true;
        Ok(p.setting)
    }

    /// Applies a parameter file's text (see the module docs): the values taken, and a message
    /// for each one skipped. `Err` when the text is not a parameter file at all.
    pub fn apply_file(&mut self, text: &str) -> Result<(Vec<Setting>, Vec<String>), String> {
        let table: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        let mut taken = Vec::new();
        let mut skipped = Vec::new();
        for (name, v) in &table {
            let Some(i) = self.index_of(name) else {
                skipped.push(format!("{name}: no such parameter (skipped)"));
                continue;
            };
            let x = match v {
                toml::Value::Float(f) => *f,
                toml::Value::Integer(n) => *n as f64,
                _ => {
                    skipped.push(format!("{name}: not a number (skipped)"));
                    continue;
                }
            };
            match self.set(i, x) {
                Ok(s) => taken.push(s),
                Err(why) => skipped.push(format!("{name} = {x}: {why} (skipped)")),
            }
        }
        Ok((taken, skipped))
    }

    /// The file's text: the persisted parameters, one `NAME = value` line each.
    pub fn file_text(&self) -> String {
        let mut s = String::from(
            "# totflow parameters set over MAVLink (PARAM_SET); they override the command line.\n",
        );
        for p in self.list.iter().filter(|p| p.persisted) {
            match p.ty {
                ParamType::Int32 => s.push_str(&format!("{} = {}\n", p.name, p.value as i64)),
                ParamType::Real32 => s.push_str(&format!("{} = {:?}\n", p.name, p.value)),
            }
        }
        s
    }
}

/// Longest parameter file read, bytes.
const MAX_FILE: usize = 64 * 1024;

/// The parameter file (see the module docs).
#[derive(Debug)]
pub struct ParamFile {
    path: PathBuf,
    /// The file on disk could not be parsed: keep it aside before the first write.
    corrupt: bool,
}

impl ParamFile {
    /// Loads `path` into `params` (a missing file is an empty one); messages for the log.
    pub fn load(path: &Path, params: &mut Params) -> (ParamFile, Vec<Setting>, Vec<String>) {
        let mut f = ParamFile {
            path: path.to_path_buf(),
            corrupt: false,
        };
        // A parameter file is short; something endless (/dev/zero) must not hang us.
        let read = |path: &Path| -> std::io::Result<Vec<u8>> {
            use std::io::Read;
            let mut b = Vec::new();
            std::fs::File::open(path)?
                .take(MAX_FILE as u64 + 1)
                .read_to_end(&mut b)?;
            if b.len() > MAX_FILE {
                return Err(std::io::Error::other("longer than 64 KiB"));
            }
            Ok(b)
        };
        let text = match read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return (f, Vec::new(), Vec::new());
            }
            Err(e) => {
                return (
                    f,
                    Vec::new(),
                    vec![format!(
                        "params file {}: cannot be read ({e}); using the command line's values",
                        path.display()
                    )],
                );
            }
        };
        let parsed = std::str::from_utf8(&text)
            .map_err(|_| "not UTF-8 text".to_string())
            .and_then(|t| params.apply_file(t));
        match parsed {
            Ok((taken, skipped)) => {
                let msgs = skipped
                    .into_iter()
                    .map(|m| format!("params file {}: {m}", path.display()))
                    .collect();
                (f, taken, msgs)
            }
            Err(why) => {
                f.corrupt = true;
                let msg = format!(
                    "params file {} is corrupt ({}); using the command line's values (it is kept as {}.corrupt when a parameter is next set)",
                    path.display(),
                    why.lines().next().unwrap_or(""),
                    path.display()
                );
                (f, Vec::new(), vec![msg])
            }
        }
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the persisted parameters atomically.
    pub fn save(&mut self, params: &Params) -> std::io::Result<()> {
        if self.corrupt {
            let mut aside = self.path.clone().into_os_string();
            aside.push(".corrupt");
            // Best effort: the file may have gone meanwhile.
            let _ = std::fs::rename(&self.path, &aside);
            self.corrupt = false;
        }
        write_atomically(&self.path, params.file_text().as_bytes())
    }
}

/// Writes `bytes` to `path` through a temporary file beside it, fsynced, renamed over `path`.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.to_path_buf().into_os_string();
    tmp.push(format!(".tmp{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && let Ok(d) = std::fs::File::open(dir)
        {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    fn init() -> Initial {
        Initial {
            rate_hz: 100.0,
            min_quality: 20,
            method: Method::Xcorr,
            messages: 7,
            mount_yaws_deg: vec![0.0, 90.0],
        }
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("totflow-params-{}-{name}", std::process::id()));
        let _ = std::fs::remove_file(&d);
        d
    }

    #[test]
    fn table_names_ranges_and_types() {
        let mut p = Params::new(&init());
        let names: Vec<&str> = (0..p.len())
            .map(|i| p.get(i).unwrap().name.as_str())
            .collect();
        assert_eq!(
            names,
            [
                "TF_RATE",
                "TF_MIN_QUAL",
                "TF_METHOD",
                "TF_MSGS",
                "TF_YAW1",
                "TF_YAW2"
            ]
        );
        assert!(names.iter().all(|n| n.len() <= 16));
        let rate = p.index_of("TF_RATE").unwrap();
        assert_eq!(p.set(rate, 50.0), Ok(Setting::Rate));
        assert_eq!(p.set(rate, 0.5), Err("out of range"));
        assert_eq!(p.set(rate, f64::NAN), Err("not a finite number"));
        assert_eq!(p.value(Setting::Rate), Some(50.0));
        let q = p.index_of("TF_MIN_QUAL").unwrap();
        assert_eq!(p.set(q, 20.5), Err("not an integer"));
        assert_eq!(p.set(q, 256.0), Err("out of range"));
        let m = p.index_of("TF_MSGS").unwrap();
        assert!(p.set(m, 4.0).is_err(), "heartbeat alone has no flow");
        assert_eq!(p.set(m, 6.0), Ok(Setting::Messages));
        let y2 = p.index_of("TF_YAW2").unwrap();
        assert_eq!(p.set(y2, -45.0), Ok(Setting::MountYaw(1)));
        assert_eq!(method_of_code(method_code(Method::Hybrid)), Method::Hybrid);
    }

    #[test]
    fn file_round_trip_only_what_was_set() {
        let mut p = Params::new(&init());
        let r = p.index_of("TF_RATE").unwrap();
        p.set(r, 250.0).unwrap();
        let me = p.index_of("TF_METHOD").unwrap();
        p.set(me, 0.0).unwrap();
        let path = tmp("rt.toml");
        let (mut f, taken, msgs) = ParamFile::load(&path, &mut Params::new(&init()));
        assert!(taken.is_empty() && msgs.is_empty(), "missing file = empty");
        f.save(&p).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("TF_RATE = 250.0") && text.contains("TF_METHOD = 0"),
            "{text}"
        );
        assert!(!text.contains("TF_YAW1"), "never set: not kept");
        let mut q = Params::new(&init());
        let (_, taken, msgs) = ParamFile::load(&path, &mut q);
        assert_eq!(taken, vec![Setting::Method, Setting::Rate]);
        assert!(msgs.is_empty(), "{msgs:?}");
        assert_eq!(q.value(Setting::Rate), Some(250.0));
        assert_eq!(q.value(Setting::Method), Some(0.0));
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn bad_files_are_reported_not_used() {
        let path = tmp("bad.toml");
        std::fs::write(
            &path,
            "TF_RATE = 5000\nTF_NOPE = 1\nTF_METHOD = \"x\"\nTF_MIN_QUAL = 30\n",
        )
        .unwrap();
        let mut p = Params::new(&init());
        let (_, taken, msgs) = ParamFile::load(&path, &mut p);
        assert_eq!(taken, vec![Setting::MinQuality]);
        assert_eq!(msgs.len(), 3, "{msgs:?}");
        assert!(
            msgs.iter()
                .any(|m| m.contains("TF_RATE = 5000: out of range")),
            "{msgs:?}"
        );
        assert_eq!(p.value(Setting::Rate), Some(100.0));
        // Not TOML at all: nothing used, and kept aside when next written.
        std::fs::write(&path, "TF_RATE = = 3\n\u{0}").unwrap();
        let mut p = Params::new(&init());
        let (mut f, taken, msgs) = ParamFile::load(&path, &mut p);
        assert!(taken.is_empty());
        assert!(msgs[0].contains("corrupt"), "{msgs:?}");
        assert_eq!(p, Params::new(&init()));
        let r = p.index_of("TF_RATE").unwrap();
        p.set(r, 10.0).unwrap();
        f.save(&p).unwrap();
        let mut aside = path.clone().into_os_string();
        aside.push(".corrupt");
        assert!(std::fs::read_to_string(&aside).unwrap().contains("= = 3"));
        assert!(
            std::fs::read_to_string(&path)
                .unwrap()
                .contains("TF_RATE = 10.0")
        );
        let _ = std::fs::remove_file(&path);
        let _ = std::fs::remove_file(&aside);
        // Not writable: an error, nothing half-written.
        let mut nowhere = ParamFile {
            path: PathBuf::from("/nonexistent-dir/p.toml"),
            corrupt: false,
        };
        assert!(nowhere.save(&p).is_err());
    }
}
