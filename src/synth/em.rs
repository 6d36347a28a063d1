//! Electromagnetic tracking exports in the NDI Track CSV layout (Aurora, 5-DOF sensors): the
//! writer for synthetic ground truth, and a minimal reader that the evaluation can grow from.
//!
//! Layout (one header row, then one row per tracker frame):
//! `Tools,<port label>,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error[,<port label>,Frame,...]`
//! Every row starts with the number of tools; each tool block repeats the port label.
//! Missing samples have state `Missing` and the value `-3.697314E28` in every number field.
//! A `Time [sec]` column after `Frame` (newer NDI Track versions) is read if present.
//! Quaternions are (Q0 = w, Qx, Qy, Qz) rotating sensor coordinates into tracker coordinates;
//! positions are millimetres in the tracker frame. A 5-DOF sensor has no meaningful roll: the
//! rotation is the one that takes the tracker z axis to the sensor axis by the shortest arc.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Unit, UnitQuaternion, Vector3};

use crate::error::{io_err, Error, Result};

/// NDI's value for a field without data.
pub const NDI_MISSING: f64 = -3.697314e28;

/// Rate of an NDI Aurora in its default mode.
pub const EM_RATE_HZ: f64 = 40.0;

#[derive(Debug, Clone, PartialEq)]
pub struct EmSample {
    /// Tracker frame counter (40 Hz for the synthetic exports: EM time = Frame / 40 s).
    pub frame: u64,
    /// Seconds, when the export has a `Time [sec]` column.
    pub time_s: Option<f64>,
    /// `None` when the sensor was missing in this frame.
    pub pose: Option<EmPose>,
    pub state: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EmPose {
    /// Sensor-to-tracker rotation.
    pub rotation: UnitQuaternion<f64>,
    pub position_mm: Vector3<f64>,
    pub error: f64,
}

impl EmPose {
    /// The sensor axis (its z axis) in tracker coordinates: the only meaningful direction of
    /// a 5-DOF sensor.
    pub fn axis(&self) -> Vector3<f64> {
        self.rotation * Vector3::z()
    }
}

#[derive(Debug, Clone)]
pub struct EmTool {
    pub port: String,
    pub samples: Vec<EmSample>,
}

/// The 5-DOF convention: the shortest-arc rotation from tracker z to `axis`.
pub fn rotation_from_axis(axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), axis).unwrap_or_else(|| {
        // Axis opposite to z: any half turn about a perpendicular.
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::x()), std::f64::consts::PI)
    })
}

/// Write one tool's samples as an NDI Track CSV export.
pub fn write_ndi_csv(port: &str, samples: &[EmSample]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Tools,{port},Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error"
    );
    for smp in samples {
        match &smp.pose {
            Some(p) => {
                let q = p.rotation.quaternion();
                let _ = writeln!(
                    s,
                    "1,{port},{},1,OK,{:.7},{:.7},{:.7},{:.7},{:.3},{:.3},{:.3},{:.7}",
                    smp.frame,
                    q.w,
                    q.i,
                    q.j,
                    q.k,
                    p.position_mm.x,
                    p.position_mm.y,
                    p.position_mm.z,
                    p.error
                );
            }
            None => {
                let m = "-3.697314E28";
                let _ = writeln!(
                    s,
                    "1,{port},{},1,Missing,{m},{m},{m},{m},{m},{m},{m},{m}",
                    smp.frame
                );
            }
        }
    }
    s
}

struct Block {
    port: usize,
    frame: usize,
    time: Option<usize>,
    state: usize,
    q: [usize; 4],
    t: [usize; 3],
    error: Option<usize>,
}

/// Read an NDI Track CSV export: every tool block of the header, every row.
pub fn read_ndi_csv(path: &Path) -> Result<Vec<EmTool>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    parse_ndi_csv(&text)
        .map_err(|m| Error::input(path, format!("not an NDI Track CSV export: {m}")))
}

pub fn parse_ndi_csv(text: &str) -> std::result::Result<Vec<EmTool>, String> {
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<&str> = lines
        .next()
        .ok_or("the file is empty")?
        .split(',')
        .map(str::trim)
        .collect();
    if header.first().copied() != Some("Tools") {
        return Err("the header does not start with \"Tools\"".into());
    }
    // A tool block starts at the column before its "Frame" column.
    let starts: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(i, h)| **h == "Frame" && *i > 0)
        .map(|(i, _)| i - 1)
        .collect();
    if starts.is_empty() {
        return Err("no tool block (no \"Frame\" column)".into());
    }
    let mut blocks = Vec::new();
    for (b, &st) in starts.iter().enumerate() {
        let end = starts.get(b + 1).copied().unwrap_or(header.len());
        let find = |name: &str| (st..end).find(|&i| header[i] == name);
        let need =
            |name: &str| find(name).ok_or(format!("tool block {} has no \"{name}\" column", b + 1));
        blocks.push(Block {
            port: st,
            frame: st + 1,
            time: find("Time [sec]"),
            state: need("State")?,
            q: [need("Q0")?, need("Qx")?, need("Qy")?, need("Qz")?],
            t: [need("Tx")?, need("Ty")?, need("Tz")?],
            error: find("Error"),
        });
    }
    let mut tools: Vec<EmTool> = blocks
        .iter()
        .map(|b| EmTool {
            port: header[b.port].to_string(),
            samples: Vec::new(),
        })
        .collect();
    for (ln, line) in lines.enumerate() {
        let row: Vec<&str> = line.split(',').map(str::trim).collect();
        let row_no = ln + 2;
        for (b, tool) in blocks.iter().zip(tools.iter_mut()) {
            let Some(frame) = row.get(b.frame) else {
                continue;
            };
            let frame: u64 = frame
                .parse()
                .map_err(|_| format!("line {row_no}: Frame \"{frame}\" is not a number"))?;
            let state = row.get(b.state).copied().unwrap_or("").to_string();
            let num = |i: usize| -> Option<f64> {
                row.get(i)
                    .and_then(|v| v.parse::<f64>().ok())
                    .filter(|v| v.is_finite() && v.abs() < 1e20)
            };
            let time_s = b.time.and_then(num);
            let q: Option<Vec<f64>> = b.q.iter().map(|&i| num(i)).collect();
            let t: Option<Vec<f64>> = b.t.iter().map(|&i| num(i)).collect();
            let pose = match (state.as_str(), q, t) {
                ("OK", Some(q), Some(t)) | ("Partially Out of Volume", Some(q), Some(t)) => {
                    let quat = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
                    if quat.norm() < 0.5 {
                        return Err(format!("line {row_no}: quaternion is not unit"));
                    }
                    Some(EmPose {
                        rotation: UnitQuaternion::from_quaternion(quat),
                        position_mm: Vector3::new(t[0], t[1], t[2]),
                        error: b.error.and_then(num).unwrap_or(0.0),
                    })
                }
                _ => None,
            };
            tool.samples.push(EmSample {
                frame,
                time_s,
                pose,
                state,
            });
        }
    }
    Ok(tools)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_missing_samples() {
        let samples = vec![
            EmSample {
                frame: 100,
                time_s: None,
                pose: Some(EmPose {
                    rotation: rotation_from_axis(&Vector3::new(0.1, 0.2, 0.9).normalize()),
                    position_mm: Vector3::new(1.5, -2.25, 300.125),
                    error: 0.12,
                }),
                state: "OK".into(),
            },
            EmSample {
                frame: 101,
                time_s: None,
                pose: None,
                state: "Missing".into(),
            },
        ];
        let text = write_ndi_csv("Port 0x0A: Aurora 5DOF", &samples);
        let tools = parse_ndi_csv(&text).unwrap();
        assert_eq!(tools.len(), 1);
        assert_eq!(tools[0].samples.len(), 2);
        let p = tools[0].samples[0].pose.as_ref().unwrap();
        assert!((p.position_mm - Vector3::new(1.5, -2.25, 300.125)).norm() < 1e-9);
        assert!(p.axis().angle(&Vector3::new(0.1, 0.2, 0.9)) < 1e-6);
        assert!(tools[0].samples[1].pose.is_none());
        assert_eq!(tools[0].samples[1].state, "Missing");
    }

    #[test]
    fn reads_two_tools_and_time_column() {
        let text = "Tools,Port 0x01,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Port 0x02,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error\n\
                    2,Port 0x01,7,0.175,1,OK,1,0,0,0,1,2,3,0.1,Port 0x02,7,1,Missing,-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28\n";
        let tools = parse_ndi_csv(text).unwrap();
        assert_eq!(tools.len(), 2);
        assert_eq!(tools[0].samples[0].time_s, Some(0.175));
        assert!(tools[0].samples[0].pose.is_some());
        assert!(tools[1].samples[0].pose.is_none());
    }
}
