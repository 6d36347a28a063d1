//! EM tracking exports: NDI Track CSV and the NDI Combined API (CAPI) sample's CSV.
//!
//! Both put one tracker frame per row and repeat one block of columns per tool:
//!
//! - NDI Track: header `Tools,<port label>,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error[,...]`;
//!   every row starts with the number of tools. Optical tools add marker columns after
//!   `Error` (their own `State,Tx,Ty,Tz`). A value without data is `-3.697314E28`.
//! - CAPI sample (`capisample`'s `writeCSV`): header
//!   `#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers[,...]`;
//!   a missing transform is written `Missing,,,,,,,,` (empty values).
//!
//! A tool block starts at the column before its `Frame`/`Frame#` column (the port label in
//! NDI Track, `ToolInfo` in CAPI). Within a block the first `Q0..Qz`, `Tx..Tz` are the tool's
//! transform (later `Tx` columns belong to markers). A time column (`Time [sec]`, `Time`,
//! `Timestamp`, CAPI variants' `timespec_s` + `timespec_ns`) is used when present.
//! Quaternions are (Q0 = w, Qx, Qy, Qz) rotating sensor coordinates into tracker coordinates;
//! positions are millimetres in the tracker frame. For a 5-DOF sensor only the sensor axis
//! (its z axis) is meaningful.
//!
//! A sample has a pose when its state is usable (`OK`, `Enabled`, `Valid`, `Partially Out of
//! Volume`) and none of its values is empty or the sentinel; anything else (`Missing`, `Out of
//! Volume`, `Disabled`, …) is a sample without a pose, counted by state. A value that is not a
//! number is an error naming the file, the line and the column.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{io_err, Error, Result};

/// NDI's value for a field without data.
pub const NDI_SENTINEL: f64 = -3.697314e28;

/// Which program wrote the export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmLayout {
    NdiTrack,
    Capi,
}

/// Where the time of a sample comes from (`evaluation.em_time`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmTimeSource {
    /// The time column if the export has one, else frame number / rate.
    #[default]
    Auto,
    /// The time column (an error without one).
    Column,
    /// Frame number / `evaluation.em_rate_hz`.
    Frame,
}

/// A measured sensor pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmPose {
    /// Sensor-to-tracker rotation.
    pub rotation: UnitQuaternion<f64>,
    pub position_mm: Vector3<f64>,
    /// The tracker's own RMS error value, if written.
    pub error: Option<f64>,
}

impl EmPose {
    /// The sensor axis (its z axis) in tracker coordinates: the only meaningful direction of a
    /// 5-DOF sensor.
    pub fn axis(&self) -> Vector3<f64> {
        self.rotation * Vector3::z()
    }
}

/// One row of one tool.
#[derive(Debug, Clone, PartialEq)]
pub struct EmSample {
    /// Line of the export (1-based).
    pub line: usize,
    pub frame: u64,
    /// Seconds from the time column, if the export has one.
    pub time_s: Option<f64>,
    pub state: String,
    /// `None`: no usable pose in this row (state or sentinel).
    pub pose: Option<EmPose>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EmTool {
    /// NDI Track: the port label of the header (`Port:01`, `Port 0x0A: Aurora 5DOF …`);
    /// CAPI: the `ToolInfo` cell of the first row (`<tool id> s/n:<serial>`).
    pub name: String,
    /// CAPI: the `PortHandle` cell of the first row (`Port:10`); NDI Track: the port label.
    pub port: String,
    pub has_time_column: bool,
    pub samples: Vec<EmSample>,
}

impl EmTool {
    /// Samples without a pose, by state (a usable state with a sentinel value counts as
    /// `"<state> (no data)"`).
    pub fn missing_by_state(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for s in self.samples.iter().filter(|s| s.pose.is_none()) {
            let key = if usable_state(&s.state) {
                format!("{} (no data)", s.state)
            } else if s.state.is_empty() {
                "(empty)".to_string()
            } else {
                s.state.clone()
            };
            *m.entry(key).or_insert(0) += 1;
        }
        m
    }

    pub fn num_with_pose(&self) -> usize {
        self.samples.iter().filter(|s| s.pose.is_some()).count()
    }

    /// Whether `selector` picks this tool: a case-insensitive substring of its name or port.
    pub fn matches(&self, selector: &str) -> bool {
        let s = selector.to_lowercase();
        self.name.to_lowercase().contains(&s) || self.port.to_lowercase().contains(&s)
    }

    fn describe(&self) -> String {
        if self.name == self.port {
            format!("\"{}\"", self.name)
        } else {
            format!("\"{}\" ({})", self.name, self.port)
        }
    }
}

/// A whole export.
#[derive(Debug, Clone, PartialEq)]
pub struct EmExport {
    pub path: PathBuf,
    pub layout: EmLayout,
    pub tools: Vec<EmTool>,
}

/// A tool's usable samples on one clock: strictly increasing EM times (seconds).
#[derive(Debug, Clone, PartialEq)]
pub struct EmTrack {
    pub times_s: Vec<f64>,
    pub poses: Vec<EmPose>,
    /// Every row of the tool, with or without a pose.
    pub rows: usize,
    pub missing_by_state: BTreeMap<String, usize>,
    /// Rows repeating the previous row's frame (dropped).
    pub duplicate_frames: usize,
    /// `column` or `frame_rate`.
    pub time_source: String,
}

/// States whose values are a pose.
pub fn usable_state(state: &str) -> bool {
    ["ok", "enabled", "valid", "partially out of volume"].contains(&state.to_lowercase().as_str())
}

/// Read an export; errors name the file, line and column.
pub fn read_em_export(path: &Path) -> Result<EmExport> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let text = String::from_utf8_lossy(&bytes);
    let (layout, tools) = parse_em_export(&text).map_err(|m| Error::input(path, m))?;
    Ok(EmExport {
        path: path.to_path_buf(),
        layout,
        tools,
    })
}

impl EmExport {
    /// The tool `selector` picks (see [`EmTool::matches`]); without a selector, the only tool.
    pub fn tool(&self, selector: Option<&str>) -> Result<&EmTool> {
        let list = || {
            self.tools
                .iter()
                .map(EmTool::describe)
                .collect::<Vec<_>>()
                .join(", ")
        };
        match selector {
            None if self.tools.len() == 1 => Ok(&self.tools[0]),
            None => Err(Error::input(
                &self.path,
                format!(
                    "{} tools in the export ({}); choose one with evaluation.em_tool",
                    self.tools.len(),
                    list()
                ),
            )),
            Some(sel) => {
                let hits: Vec<&EmTool> = self.tools.iter().filter(|t| t.matches(sel)).collect();
                match hits.len() {
                    1 => Ok(hits[0]),
                    0 => Err(Error::input(
                        &self.path,
                        format!("no tool matches evaluation.em_tool = \"{sel}\"; the tools are: {}", list()),
                    )),
                    n => Err(Error::input(
                        &self.path,
                        format!(
                            "{n} tools match evaluation.em_tool = \"{sel}\" ({}); give a longer part of the port or serial number",
                            hits.iter().map(|t| t.describe()).collect::<Vec<_>>().join(", ")
                        ),
                    )),
                }
            }
        }
    }
}

impl EmTool {
    /// The tool's usable samples on one clock (time column or `frame / rate_hz`). A time that
    /// goes back is an error naming its line; a repeated frame is dropped.
    pub fn track(&self, path: &Path, source: EmTimeSource, rate_hz: f64) -> Result<EmTrack> {
        let use_column = match source {
            EmTimeSource::Auto => self.has_time_column,
            EmTimeSource::Column if !self.has_time_column => {
                return Err(Error::input(
                    path,
                    format!(
                        "evaluation.em_time = \"column\", but tool {} has no time column; use \"frame\" (frame number / em_rate_hz)",
                        self.describe()
                    ),
                ))
            }
            EmTimeSource::Column => true,
            EmTimeSource::Frame => false,
        };
        let mut times_s = Vec::new();
        let mut poses = Vec::new();
        let mut duplicate_frames = 0;
        let mut prev: Option<(u64, f64, usize)> = None;
        for s in &self.samples {
            let t = if use_column {
                match s.time_s {
                    Some(t) => t,
                    None => continue,
                }
            } else {
                s.frame as f64 / rate_hz
            };
            if let Some((frame, t_prev, line)) = prev {
                if s.frame == frame && (t - t_prev).abs() < 1e-12 {
                    duplicate_frames += 1;
                    continue;
                }
                if t <= t_prev {
                    return Err(Error::input(
                        path,
                        format!(
                            "line {}: tool {}: time {t} s (frame {}) is not after line {line}'s {t_prev} s (frame {frame})",
                            s.line,
                            self.describe(),
                            s.frame
                        ),
                    ));
                }
            }
            prev = Some((s.frame, t, s.line));
            if let Some(p) = s.pose {
                times_s.push(t);
                poses.push(p);
            }
        }
        if poses.is_empty() {
            // Say it here: otherwise the pairing fails later and blames the trajectory.
            return Err(Error::input(
                path,
                format!(
                    "tool {}: none of its {} rows has a usable pose (all missing: tool state or sentinel values); the EM export has nothing to evaluate against",
                    self.describe(),
                    self.samples.len()
                ),
            ));
        }
        Ok(EmTrack {
            times_s,
            poses,
            rows: self.samples.len(),
            missing_by_state: self.missing_by_state(),
            duplicate_frames,
            time_source: if use_column { "column" } else { "frame_rate" }.to_string(),
        })
    }
}

/// Column indices of one tool block.
struct Block {
    label: usize,
    frame: usize,
    port: Option<usize>,
    time: Option<usize>,
    time_ns: Option<usize>,
    state: usize,
    q: [usize; 4],
    t: [usize; 3],
    error: Option<usize>,
}

impl Block {
    fn last_needed(&self) -> usize {
        [self.label, self.frame, self.state, self.q[3], self.t[2]]
            .into_iter()
            .chain(self.time)
            .chain(self.time_ns)
            .chain(self.port)
            .max()
            .unwrap_or(0)
    }
}

fn is_time_header(h: &str) -> bool {
    let l = h.to_lowercase();
    l.starts_with("time") || l == "timespec_s"
}

/// Parse the text of an export: the layout and every tool with every row. The error message
/// names the line and column (file added by the caller).
pub fn parse_em_export(text: &str) -> std::result::Result<(EmLayout, Vec<EmTool>), String> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty());
    let (header_line, header) = lines.next().ok_or("the file is empty")?;
    let header: Vec<&str> = header.split(',').map(clean).collect();
    let layout = layout_of(header[0], header_line)?;
    let blocks = tool_blocks(&header, header_line)?;
    let mut tools: Vec<EmTool> = blocks
        .iter()
        .map(|b| EmTool {
            name: header[b.label].to_string(),
            port: header[b.label].to_string(),
            has_time_column: b.time.is_some(),
            samples: Vec::new(),
        })
        .collect();
    let mut first_row = true;
    for (line, text) in lines {
        let cells: Vec<&str> = text.split(',').map(clean).collect();
        let row = Row {
            line,
            cells: &cells,
            header: &header,
        };
        let count: usize = cells[0]
            .parse()
            .map_err(|_| format!("{}: \"{}\" is not a number of tools", row.at(0), cells[0]))?;
        if count == 0 {
            continue;
        }
        for (bi, (b, tool)) in blocks.iter().zip(tools.iter_mut()).enumerate() {
            if bi >= count && cells.len() <= b.label {
                break;
            }
            if cells.len() <= b.last_needed() {
                return Err(format!(
                    "line {line}: {} columns, but tool {} {} needs {}",
                    cells.len(),
                    bi + 1,
                    tool.describe(),
                    b.last_needed() + 1
                ));
            }
            if first_row && layout == EmLayout::Capi {
                tool.name = cells[b.label].to_string();
                tool.port = b.port.map_or(tool.name.clone(), |p| cells[p].to_string());
            }
            tool.samples.push(b.sample(&row)?);
        }
        first_row = false;
    }
    Ok((layout, tools))
}

/// The layout a header's first cell says.
fn layout_of(first: &str, header_line: usize) -> std::result::Result<EmLayout, String> {
    match first {
        "Tools" => Ok(EmLayout::NdiTrack),
        "#Tools" | "ToolCount" | "#Tools " => Ok(EmLayout::Capi),
        other => Err(format!(
            "line {header_line}, column 1: \"{other}\": expected an NDI Track header (\"Tools,Port…,Frame,Face,State,Q0,…\") or an NDI CAPI one (\"#Tools,ToolInfo,Frame#,PortHandle,…\")"
        )),
    }
}

/// The tool blocks of a header: each starts one column before a "Frame"/"Frame#" column.
fn tool_blocks(header: &[&str], header_line: usize) -> std::result::Result<Vec<Block>, String> {
    let starts: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(i, h)| (**h == "Frame" || **h == "Frame#") && *i > 1)
        .map(|(i, _)| i - 1)
        .collect();
    if starts.is_empty() {
        return Err(format!(
            "line {header_line}: no tool block (no \"Frame\" or \"Frame#\" column)"
        ));
    }
    let mut blocks = Vec::new();
    for (b, &st) in starts.iter().enumerate() {
        let end = starts.get(b + 1).copied().unwrap_or(header.len());
        let find = |names: &[&str]| (st + 1..end).find(|&i| names.contains(&header[i]));
        let need = |names: &[&str]| {
            find(names).ok_or(format!(
                "line {header_line}: tool block {} (from column {}) has no \"{}\" column",
                b + 1,
                st + 1,
                names[0]
            ))
        };
        let q0 = need(&["Q0"])?;
        let after = |names: &[&str], from: usize| {
            (from..end)
                .find(|&i| names.contains(&header[i]))
                .ok_or(format!(
                "line {header_line}: tool block {} (from column {}) has no \"{}\" column after Q0",
                b + 1,
                st + 1,
                names[0]
            ))
        };
        let qx = after(&["Qx"], q0)?;
        let qy = after(&["Qy"], qx)?;
        let qz = after(&["Qz"], qy)?;
        let tx = after(&["Tx"], qz)?;
        let ty = after(&["Ty"], tx)?;
        let tz = after(&["Tz"], ty)?;
        let time = (st + 1..end).find(|&i| is_time_header(header[i]));
        blocks.push(Block {
            label: st,
            frame: st + 1,
            port: find(&["PortHandle", "Port Handle"]),
            time,
            time_ns: time.and_then(|_| find(&["timespec_ns"])),
            state: need(&["State", "TransformStatus", "Status"])?,
            q: [q0, qx, qy, qz],
            t: [tx, ty, tz],
            error: (tz..end).find(|&i| header[i] == "Error"),
        });
    }
    Ok(blocks)
}

/// One data row of an export, for messages that name its line and columns.
struct Row<'a> {
    line: usize,
    cells: &'a [&'a str],
    header: &'a [&'a str],
}

impl Row<'_> {
    /// "line L, column C (its header)".
    fn at(&self, k: usize) -> String {
        format!(
            "line {}, column {} ({})",
            self.line,
            k + 1,
            self.header.get(k).unwrap_or(&"?")
        )
    }

    /// The number in column `k`: `None` when empty or of the sentinel's magnitude.
    fn num(&self, k: usize) -> std::result::Result<Option<f64>, String> {
        let v = self.cells[k];
        if v.is_empty() {
            return Ok(None);
        }
        let x: f64 = v
            .parse()
            .map_err(|_| format!("{}: \"{v}\" is not a number", self.at(k)))?;
        if !x.is_finite() {
            return Err(format!("{}: \"{v}\" is not finite", self.at(k)));
        }
        // The sentinel, and anything of its magnitude, means "no data".
        Ok((x.abs() < 1e27).then_some(x))
    }
}

impl Block {
    /// This tool's sample in `row` (which has every column the block needs).
    fn sample(&self, row: &Row) -> std::result::Result<EmSample, String> {
        let cells = row.cells;
        let frame: u64 = cells[self.frame]
            .parse::<u64>()
            .or_else(|_| {
                cells[self.frame]
                    .parse::<f64>()
                    .map(|f| f as u64)
                    .map_err(|_| ())
            })
            .map_err(|_| {
                format!(
                    "{}: frame \"{}\" is not a number",
                    row.at(self.frame),
                    cells[self.frame]
                )
            })?;
        let mut time_s = match self.time {
            Some(k) => row.num(k)?,
            None => None,
        };
        if let (Some(t), Some(k)) = (time_s, self.time_ns) {
            time_s = Some(t + row.num(k)?.unwrap_or(0.0) * 1e-9);
        }
        let state = cells[self.state].to_string();
        let pose = if usable_state(&state) {
            self.pose(row)?
        } else {
            None
        };
        Ok(EmSample {
            line: row.line,
            frame,
            time_s,
            state,
            pose,
        })
    }

    /// The pose in `row`, `None` when a value is missing (every value is still read: a bad
    /// one is an error); a quaternion far from unit norm is an error.
    fn pose(&self, row: &Row) -> std::result::Result<Option<EmPose>, String> {
        let mut read = [None; 7];
        for (slot, &k) in read.iter_mut().zip(self.q.iter().chain(&self.t)) {
            *slot = row.num(k)?;
        }
        let Some(vals) = read.into_iter().collect::<Option<Vec<f64>>>() else {
            return Ok(None);
        };
        let q = Quaternion::new(vals[0], vals[1], vals[2], vals[3]);
        let n = q.norm();
        if (n - 1.0).abs() > 0.05 {
            return Err(format!(
                "{}: quaternion (Q0, Qx, Qy, Qz) has norm {n:.4}, expected 1",
                row.at(self.q[0])
            ));
        }
        let error = match self.error {
            Some(k) if k < row.cells.len() => row.num(k)?,
            _ => None,
        };
        Ok(Some(EmPose {
            rotation: UnitQuaternion::from_quaternion(q),
            position_mm: Vector3::new(vals[4], vals[5], vals[6]),
            error,
        }))
    }
}

fn clean(cell: &str) -> &str {
    let c = cell.trim();
    c.strip_prefix('"')
        .and_then(|c| c.strip_suffix('"'))
        .unwrap_or(c)
        .trim()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRACK: &str = include_str!("../../tests/fixtures/em/ndi_track_two_tools.csv");
    const CAPI: &str = include_str!("../../tests/fixtures/em/capi_sample.csv");

    fn export(text: &str) -> EmExport {
        let (layout, tools) = parse_em_export(text).unwrap_or_else(|e| panic!("{e}"));
        EmExport {
            path: PathBuf::from("x.csv"),
            layout,
            tools,
        }
    }

    #[test]
    fn ndi_track_with_two_tools_missing_rows_and_the_sentinel() {
        let e = export(TRACK);
        assert_eq!(e.layout, EmLayout::NdiTrack);
        assert_eq!(e.tools.len(), 2);
        let scope = e.tool(Some("0x0a")).unwrap();
        let reference = e.tool(Some("0B")).unwrap();
        assert!(scope.name.contains("Aurora 5DOF"));
        assert!(scope.has_time_column && reference.has_time_column);
        assert_eq!(scope.samples.len(), 6);
        assert_eq!(scope.num_with_pose(), 4);
        // Row 3 is Missing with the sentinel; row 5 is "Partially Out of Volume" (usable).
        assert!(scope.samples[2].pose.is_none());
        assert_eq!(scope.samples[2].state, "Missing");
        assert_eq!(scope.samples[2].line, 4);
        assert!(scope.samples[4].pose.is_some());
        assert_eq!(scope.samples[4].state, "Partially Out of Volume");
        let p = scope.samples[0].pose.unwrap();
        assert!((p.position_mm - Vector3::new(-48.074, -42.33, -222.11)).norm() < 1e-9);
        assert_eq!(p.error, Some(0.164));
        assert!((p.rotation.norm() - 1.0).abs() < 1e-12);
        // "OK" with the sentinel in Tx: no data.
        assert!(scope.samples[5].pose.is_none());
        let m = scope.missing_by_state();
        assert_eq!(m.get("Missing"), Some(&1));
        assert_eq!(m.get("OK (no data)"), Some(&1));
        // The second tool is an optical tool with marker columns (its own Tx after Error).
        assert_eq!(reference.num_with_pose(), 5);
        let r = reference.samples[0].pose.unwrap();
        assert!((r.position_mm - Vector3::new(10.0, 20.0, -30.0)).norm() < 1e-9);
        assert_eq!(reference.samples[3].state, "Out of Volume");
        // Time column, and frame number / rate.
        let track = scope
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap();
        assert_eq!(track.time_source, "column");
        assert_eq!(track.times_s.len(), 4);
        assert!((track.times_s[0] - 12.5).abs() < 1e-12);
        let track = scope
            .track(Path::new("x.csv"), EmTimeSource::Frame, 40.0)
            .unwrap();
        assert_eq!(track.time_source, "frame_rate");
        assert!((track.times_s[0] - 500.0 / 40.0).abs() < 1e-12);
        // Without a selector there are two tools to choose from.
        let m = e.tool(None).unwrap_err().to_string();
        assert!(
            m.contains("2 tools") && m.contains("evaluation.em_tool"),
            "{m}"
        );
        let m = e.tool(Some("Port")).unwrap_err().to_string();
        assert!(m.contains("2 tools match"), "{m}");
        let m = e.tool(Some("0x0C")).unwrap_err().to_string();
        assert!(m.contains("no tool matches") && m.contains("0x0B"), "{m}");
        // A tool without one usable pose is said to be so, naming the export.
        let mut empty = scope.clone();
        for s in &mut empty.samples {
            s.pose = None;
        }
        let e = empty
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap_err();
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(
            m.contains("x.csv") && m.contains("none of its 6 rows has a usable pose"),
            "{m}"
        );
    }

    #[test]
    fn a_row_cut_before_its_port_column_is_an_error_not_a_panic() {
        // Found by tests/fuzz.rs: the port handle lies after the frame column.
        let text =
            "#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error\n\
                    1,610066 s/n:3A57C11E,1000\n";
        let e = parse_em_export(text).unwrap_err();
        assert!(e.contains("line 2") && e.contains("columns"), "{e}");
    }

    #[test]
    fn capi_sample_layout_with_empty_missing_values() {
        let e = export(CAPI);
        assert_eq!(e.layout, EmLayout::Capi);
        assert_eq!(e.tools.len(), 2);
        let t = e.tool(Some("Port:11")).unwrap();
        assert_eq!(t.name, "610066 s/n:3A57C11E");
        assert_eq!(t.port, "Port:11");
        assert!(!t.has_time_column);
        assert_eq!(t.samples.len(), 5);
        assert_eq!(t.num_with_pose(), 3);
        assert!(t.samples[1].pose.is_none() && t.samples[1].state == "Missing");
        assert_eq!(t.samples[3].state, "Partially Out of Volume");
        assert!(t.samples[3].pose.is_some());
        let p = t.samples[0].pose.unwrap();
        assert!((p.position_mm - Vector3::new(1.25, -2.5, -150.0)).norm() < 1e-9);
        assert!((p.axis() - Vector3::z()).norm() < 1e-9);
        // The other tool, selected by its serial number.
        let other = e.tool(Some("s/n:3B00")).unwrap();
        assert_eq!(other.port, "Port:12");
        assert_eq!(other.num_with_pose(), 4);
        let track = t
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap();
        assert_eq!(track.time_source, "frame_rate");
        assert_eq!(
            track.times_s,
            vec![1000.0 / 40.0, 1003.0 / 40.0, 1004.0 / 40.0]
        );
        assert_eq!(track.rows, 5);
        let m = t
            .track(Path::new("x.csv"), EmTimeSource::Column, 40.0)
            .unwrap_err()
            .to_string();
        assert!(m.contains("no time column"), "{m}");
    }

    #[test]
    fn a_bad_line_names_its_line_and_column() {
        let mut lines: Vec<String> = TRACK.lines().map(String::from).collect();
        lines[3 - 1] = lines[3 - 1].replacen("-222.174", "-222.1x4", 1);
        let e = parse_em_export(&lines.join("\n")).unwrap_err();
        assert!(e.contains("line 3, column 13 (Tz)"), "{e}");
        assert!(e.contains("\"-222.1x4\" is not a number"), "{e}");

        let mut lines: Vec<String> = CAPI.lines().map(String::from).collect();
        lines[4 - 1] = lines[4 - 1].replacen("1002", "ten", 1);
        let e = parse_em_export(&lines.join("\n")).unwrap_err();
        assert!(e.contains("line 4, column 3 (Frame#)"), "{e}");

        let e = parse_em_export(
            "Tools,Port:01,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz\n1,Port:01,1,1,OK,1,0,0\n",
        )
        .unwrap_err();
        assert!(e.contains("line 2") && e.contains("needs 12"), "{e}");
        let e = parse_em_export(
            "Tools,Port:01,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz\n1,Port:01,1,1,OK,2,0,0,0,1,2,3\n",
        )
        .unwrap_err();
        assert!(
            e.contains("line 2, column 6 (Q0)") && e.contains("norm"),
            "{e}"
        );
        let e = parse_em_export("frame,x,y\n1,2,3\n").unwrap_err();
        assert!(e.contains("line 1, column 1"), "{e}");
        // Through the file reader: the path is named, exit code 2.
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bad.csv");
        std::fs::write(
            &p,
            "Tools,Port:01,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz\nx\n",
        )
        .unwrap();
        let e = read_em_export(&p).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(
            m.contains("bad.csv") && m.contains("line 2, column 1"),
            "{m}"
        );
    }

    #[test]
    fn capi_variant_with_timespec_columns() {
        let text = "ToolCount,ToolInfo,Frame#,PortHandle,Face#,timespec_s,timespec_ns,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers\n\
                    1,610066 s/n:1,7,Port:10,0,1700000000,250000000,Enabled,1,0,0,0,1,2,3,0.1,0\n\
                    1,610066 s/n:1,8,Port:10,0,1700000000,275000000,Enabled,1,0,0,0,1,2,3,0.1,0\n";
        let e = export(text);
        assert_eq!(e.layout, EmLayout::Capi);
        let t = e.tool(None).unwrap();
        assert!(t.has_time_column);
        let track = t
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap();
        assert_eq!(track.time_source, "column");
        assert!((track.times_s[1] - track.times_s[0] - 0.025).abs() < 1e-6);
        assert!((track.times_s[0] - 1_700_000_000.25).abs() < 1e-6);
    }

    #[test]
    fn reads_what_the_synthetic_phantom_writes() {
        use crate::geometry::pose::rotation_from_axis;
        use crate::synth::em::{write_ndi_csv, EmPose as SynthPose, EmSample as SynthSample};
        let axis = Vector3::new(0.1, 0.2, 0.9).normalize();
        let samples = vec![
            SynthSample {
                frame: 100,
                time_s: None,
                pose: Some(SynthPose {
                    rotation: rotation_from_axis(&axis),
                    position_mm: Vector3::new(1.5, -2.25, 300.125),
                    error: 0.12,
                }),
                state: "OK".into(),
            },
            SynthSample {
                frame: 101,
                time_s: None,
                pose: None,
                state: "Missing".into(),
            },
        ];
        let e = export(&write_ndi_csv("Port 0x0A: Aurora 5DOF", &samples));
        assert_eq!(e.layout, EmLayout::NdiTrack);
        let t = e.tool(None).unwrap();
        assert_eq!(t.port, "Port 0x0A: Aurora 5DOF");
        assert_eq!(t.samples.len(), 2);
        let p = t.samples[0].pose.unwrap();
        assert!((p.position_mm - Vector3::new(1.5, -2.25, 300.125)).norm() < 1e-9);
        assert!(p.axis().angle(&axis) < 1e-6);
        assert!(t.samples[1].pose.is_none());
        assert_eq!(t.samples[1].state, "Missing");
        assert_eq!(t.samples[1].frame, 101);
    }

    #[test]
    fn time_going_back_is_an_error_and_repeated_frames_are_dropped() {
        let text = "Tools,Port:01,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error\n\
                    1,Port:01,10,1,OK,1,0,0,0,1,2,3,0.1\n\
                    1,Port:01,10,1,OK,1,0,0,0,1,2,3,0.1\n\
                    1,Port:01,11,1,OK,1,0,0,0,1,2,3,0.1\n\
                    1,Port:01,9,1,OK,1,0,0,0,1,2,3,0.1\n";
        let e = export(text);
        let m = e.tools[0]
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap_err()
            .to_string();
        assert!(m.contains("line 5") && m.contains("line 4"), "{m}");
        let ok: String = text.lines().take(4).map(|l| format!("{l}\n")).collect();
        let t = export(&ok).tools[0]
            .track(Path::new("x.csv"), EmTimeSource::Auto, 40.0)
            .unwrap();
        assert_eq!(t.duplicate_frames, 1);
        assert_eq!(t.times_s.len(), 2);
    }
}
