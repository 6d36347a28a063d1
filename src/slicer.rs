//! 3D Slicer markups files (`.mrk.json`): control points read as CT landmarks, and a
//! trajectory written as a markups curve. Slicer states each file's `coordinateSystem` (LPS,
//! its default for files since 4.11, or RAS; missing or empty means LPS); points are converted
//! to and from the mesh's system (LPS <-> RAS negates x and y). Only millimetres.

use std::path::Path;

use nalgebra::Point3;

use crate::config::AnatomicalFrame;
use crate::error::{Error, Result};

/// A control point of a markups file, converted into the mesh's coordinate system.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkupPoint {
    pub label: String,
    pub position_mm: Point3<f64>,
    /// The file's coordinate system.
    pub from: AnatomicalFrame,
}

pub fn convert(p: Point3<f64>, from: AnatomicalFrame, to: AnatomicalFrame) -> Point3<f64> {
    if from == to {
        p
    } else {
        Point3::new(-p.x, -p.y, p.z)
    }
}

/// The defined control points of a 3D Slicer markups file (`.mrk.json`), every markup node
/// of it, in `target` coordinates. Errors name the file and the JSON path.
pub fn read_markups(path: &Path, target: AnatomicalFrame) -> Result<Vec<MarkupPoint>> {
    let bytes = std::fs::read(path)
        .map_err(|e| Error::input(path, format!("cannot read the markups file: {e}")))?;
    let root: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| Error::input(path, format!("not JSON: {e}")))?;
    let bad = |m: String| Error::input(path, m);
    let markups = root
        .get("markups")
        .and_then(|m| m.as_array())
        .ok_or_else(|| {
            bad("not a 3D Slicer markups file: no \"markups\" list (expected a .mrk.json)".into())
        })?;
    let mut out = Vec::new();
    for (i, m) in markups.iter().enumerate() {
        let at = format!("markups[{i}]");
        let from = match m.get("coordinateSystem").and_then(|c| c.as_str()) {
            None | Some("") | Some("LPS") => AnatomicalFrame::Lps,
            Some("RAS") => AnatomicalFrame::Ras,
            Some(other) => {
                return Err(bad(format!(
                    "{at}.coordinateSystem: \"{other}\", expected \"LPS\" or \"RAS\""
                )))
            }
        };
        if let Some(u) = m.get("coordinateUnits") {
            if u.as_str() != Some("mm") {
                return Err(bad(format!(
                    "{at}.coordinateUnits: {u}, expected \"mm\" (convert the markups to millimetres)"
                )));
            }
        }
        let Some(points) = m.get("controlPoints") else {
            continue;
        };
        let points = points
            .as_array()
            .ok_or_else(|| bad(format!("{at}.controlPoints: expected a list")))?;
        for (j, p) in points.iter().enumerate() {
            let at = format!("{at}.controlPoints[{j}]");
            let label = p
                .get("label")
                .and_then(|l| l.as_str())
                .ok_or_else(|| bad(format!("{at}.label: expected a string")))?
                .to_string();
            let status = p.get("positionStatus").and_then(|s| s.as_str());
            if matches!(status, Some("undefined") | Some("missing")) {
                continue;
            }
            let xyz: Option<Vec<f64>> = p.get("position").and_then(|v| {
                v.as_array()
                    .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            });
            let xyz = match xyz {
                Some(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => v,
                _ => {
                    return Err(bad(format!(
                        "{at}.position (\"{label}\"): expected three finite numbers"
                    )))
                }
            };
            out.push(MarkupPoint {
                label,
                position_mm: convert(Point3::new(xyz[0], xyz[1], xyz[2]), from, target),
                from,
            });
        }
    }
    Ok(out)
}

/// A control point of a markups curve: where, when (its label), and the camera's axes.
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    /// Shown by Slicer next to the point, e.g. `12.30 s`.
    pub label: String,
    /// Free text (frame name, localization route).
    pub description: String,
    /// In the coordinate system the curve is written in.
    pub position_mm: Point3<f64>,
    /// Camera-to-CT rotation (columns: the camera's x, y, z axes; z is the viewing direction).
    pub orientation: nalgebra::Matrix3<f64>,
}

/// Write `points` as one 3D Slicer markups curve (`.mrk.json`, markups schema 1.0.3) named
/// `name`, in `frame` (stated in the file, millimetres). Its control points' labels are hidden
/// in the views (hundreds of them would cover the path); Slicer lists them in the Markups
/// module, and the Endoscopy module flies along the curve.
pub fn write_markups_curve(
    path: &Path,
    name: &str,
    frame: AnatomicalFrame,
    points: &[CurvePoint],
) -> Result<()> {
    let control: Vec<serde_json::Value> = points
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let o = &p.orientation;
            serde_json::json!({
                "id": (k + 1).to_string(),
                "label": p.label,
                "description": p.description,
                "associatedNodeID": "",
                "position": [p.position_mm.x, p.position_mm.y, p.position_mm.z],
                // Row-major, as Slicer writes it.
                "orientation": [o[(0, 0)], o[(0, 1)], o[(0, 2)], o[(1, 0)], o[(1, 1)], o[(1, 2)],
                                o[(2, 0)], o[(2, 1)], o[(2, 2)]],
                "selected": true,
                "locked": true,
                "visibility": true,
                "positionStatus": "defined"
            })
        })
        .collect();
    let doc = serde_json::json!({
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [{
            "type": "Curve",
            "name": name,
            "coordinateSystem": match frame {
                AnatomicalFrame::Lps => "LPS",
                AnatomicalFrame::Ras => "RAS",
            },
            "coordinateUnits": "mm",
            "locked": true,
            "fixedNumberOfControlPoints": false,
            "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": points.len(),
            "curveType": "Linear",
            "controlPoints": control,
            "measurements": [],
            "display": {
                "visibility": true,
                "opacity": 1.0,
                "color": [0.9, 0.5, 0.1],
                "selectedColor": [1.0, 0.55, 0.1],
                "propertiesLabelVisibility": true,
                "pointLabelsVisibility": false,
                "glyphType": "Sphere3D",
                "glyphScale": 0.6,
                "lineThickness": 0.3
            }
        }]
    });
    crate::atomic::write_json_atomic(path, &doc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_curve_written_in_lps_reads_back_in_either_system() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("t.mrk.json");
        let points: Vec<CurvePoint> = (0..3)
            .map(|k| CurvePoint {
                label: format!("{:.2} s", k as f64 * 0.1),
                description: format!("frame {k}"),
                position_mm: Point3::new(1.0 + k as f64, -2.0, 3.5),
                orientation: nalgebra::Matrix3::identity(),
            })
            .collect();
        write_markups_curve(&path, "p01 trajectory", AnatomicalFrame::Lps, &points).unwrap();
        let lps = read_markups(&path, AnatomicalFrame::Lps).unwrap();
        assert_eq!(lps.len(), 3);
        assert_eq!(lps[2].label, "0.20 s");
        assert_eq!(lps[2].position_mm, Point3::new(3.0, -2.0, 3.5));
        assert_eq!(lps[0].from, AnatomicalFrame::Lps);
        let ras = read_markups(&path, AnatomicalFrame::Ras).unwrap();
        assert_eq!(ras[2].position_mm, Point3::new(-3.0, 2.0, 3.5));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v["markups"][0]["type"], "Curve");
        assert_eq!(v["markups"][0]["coordinateUnits"], "mm");
        assert_eq!(v["markups"][0]["controlPoints"][0]["orientation"][4], 1.0);
    }
}
