//! Electromagnetic tracking exports in the NDI Track CSV layout (Aurora, 5-DOF sensors): the
//! writer for synthetic ground truth. The reader is `crate::evaluation::em`.
//!
//! Layout (one header row, then one row per tracker frame):
//! `Tools,<port label>,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error[,<port label>,Frame,...]`
//! Every row starts with the number of tools; each tool block repeats the port label.
//! Missing samples have state `Missing` and the value `-3.697314E28` in every number field.
//! Quaternions are (Q0 = w, Qx, Qy, Qz) rotating sensor coordinates into tracker coordinates;
//! positions are millimetres in the tracker frame. A 5-DOF sensor has no meaningful roll: the
//! rotation is the one that takes the tracker z axis to the sensor axis by the shortest arc.

use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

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
