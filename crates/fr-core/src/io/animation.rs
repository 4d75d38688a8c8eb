//! Animation files: region sets, marker sets, marker trajectories (CSV), folders of OBJ frames,
//! texture bytes for GLB output. The types and their file-level checks belong to
//! [`crate::animation`]; this module only reads and writes them.
//!
//! Formats:
//! - regions: `{"regions": [{"name": "forehead", "boundary": [v, …], "interior": [v, …]}, …]}`;
//!   `boundary` is the ordered loop (last vertex joined to the first), `interior` optional
//!   (derived from the loop when absent). Checked against a mesh by `animation::RegionSet`.
//! - markers: `{"markers": [{"name": "brow_l", "vertex": 123}, …]}` (`"landmarks"` is accepted
//!   as the list's key too, so a source landmark file can serve as a marker set).
//! - trajectories: CSV `frame,marker,x,y,z`, one line per marker per frame, an optional header
//!   line; frames are integers, contiguous, each with every marker exactly once.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use glam::DVec3;
use serde::Serialize;
use serde_json::Value;

use super::{Limits, display, read_json_value, read_limited};
#[cfg(doc)]
use crate::animation::check_markers;
use crate::animation::{Marker, MarkerTrajectories, RegionFile, RegionSpec, check_marker_list, check_region_file};
use crate::mesh::{Mesh, TextureRef};
use crate::{Error, Result};

/// Reads a region file. Syntax, types, an empty list, empty or duplicate names and loops shorter
/// than 3 are checked here; everything about the mesh (edges, enclosure, overlaps) by
/// `animation::RegionSet::new`.
pub fn read_regions(path: impl AsRef<Path>) -> Result<RegionFile> {
    let path = path.as_ref();
    let v = read_json_value(path)?;
    let list = v.get("regions").and_then(Value::as_array).ok_or_else(|| Error::parse(path, None, "expected an object with a `regions` array"))?;
    let mut regions = Vec::with_capacity(list.len());
    for (i, r) in list.iter().enumerate() {
        let spec: RegionSpec = serde_json::from_value(r.clone()).map_err(|e| Error::parse(path, Some(format!("regions[{i}]")), e.to_string()))?;
        regions.push(spec);
    }
    let description = v.get("description").and_then(Value::as_str).map(str::to_string);
    let file = RegionFile { description, regions };
    check_region_file(&file, &display(path))?;
    Ok(file)
}

/// Writes a region file (pretty JSON, atomically).
pub fn write_regions(path: impl AsRef<Path>, file: &RegionFile) -> Result<()> {
    super::write_json(path, file)
}

/// Reads a marker set: `{"markers": [{"name", "vertex"}, …]}` (or `"landmarks"`), checked by
/// [`check_marker_list`] (an empty list, duplicate names or vertices); the vertex range is
/// checked against the mesh by [`check_markers`].
pub fn read_markers(path: impl AsRef<Path>) -> Result<Vec<Marker>> {
    let path = path.as_ref();
    let v = read_json_value(path)?;
    let list = v
        .get("markers")
        .or_else(|| v.get("landmarks"))
        .and_then(Value::as_array)
        .ok_or_else(|| Error::parse(path, None, "expected an object with a `markers` array"))?;
    let mut out = Vec::with_capacity(list.len());
    for (i, m) in list.iter().enumerate() {
        let mk: Marker = serde_json::from_value(m.clone()).map_err(|e| Error::parse(path, Some(format!("markers[{i}]")), e.to_string()))?;
        out.push(mk);
    }
    check_marker_list(&out, &display(path))?;
    Ok(out)
}

/// Writes a marker set (pretty JSON, atomically).
pub fn write_markers(path: impl AsRef<Path>, markers: &[Marker]) -> Result<()> {
    #[derive(Serialize)]
    struct F<'a> {
        markers: &'a [Marker],
    }
    super::write_json(path, &F { markers })
}

/// Reads marker trajectories from CSV (`frame,marker,x,y,z`). Errors name the line: a wrong
/// field count, an unreadable or non-finite number, a marker twice in a frame, frames that are
/// not contiguous, a frame lacking a marker that other frames have.
pub fn read_marker_csv(path: impl AsRef<Path>) -> Result<MarkerTrajectories> {
    let path = path.as_ref();
    let bytes = read_limited(path, Limits::default().max_file_bytes)?;
    let text = std::str::from_utf8(&bytes).map_err(|e| Error::parse(path, Some(format!("byte {}", e.valid_up_to())), "not UTF-8 text"))?;
    let mut markers: Vec<String> = Vec::new();
    let mut marker_ix: HashMap<String, usize> = HashMap::new();
    let mut frames: BTreeMap<i64, (usize, HashMap<usize, DVec3>)> = BTreeMap::new();
    let mut first = true;
    for (ln, line) in text.lines().enumerate() {
        let line_no = ln + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |m: String| Error::parse(path, Some(format!("line {line_no}")), m);
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if first {
            first = false;
            if fields.first().is_some_and(|f| f.eq_ignore_ascii_case("frame")) {
                continue;
            }
        }
        if fields.len() != 5 {
            return Err(at(format!("expected 5 fields `frame,marker,x,y,z`, found {}", fields.len())));
        }
        let frame: i64 = fields[0].parse().map_err(|_| at(format!("frame `{}` is not an integer", fields[0])))?;
        let name = fields[1];
        if name.is_empty() {
            return Err(at("empty marker name".into()));
        }
        let mut p = [0.0; 3];
        for c in 0..3 {
            let f = fields[2 + c];
            let v: f64 = f.parse().map_err(|_| at(format!("`{f}` is not a number")))?;
            if !v.is_finite() {
                return Err(at(format!("marker {name:?} in frame {frame} has a non-finite coordinate `{f}`")));
            }
            p[c] = v;
        }
        let k = match marker_ix.get(name) {
            Some(&k) => k,
            None => {
                markers.push(name.to_string());
                marker_ix.insert(name.to_string(), markers.len() - 1);
                markers.len() - 1
            }
        };
        let entry = frames.entry(frame).or_insert_with(|| (line_no, HashMap::new()));
        if entry.1.insert(k, DVec3::from_array(p)).is_some() {
            return Err(at(format!("marker {name:?} appears twice in frame {frame}")));
        }
    }
    if frames.is_empty() {
        return Err(Error::input(display(path), "no marker positions in the file"));
    }
    let mut prev: Option<i64> = None;
    let mut out = MarkerTrajectories { markers: markers.clone(), ..Default::default() };
    for (&f, (line_no, map)) in &frames {
        if let Some(p) = prev
            && f != p + 1
        {
            return Err(Error::input(display(path), format!("missing frames: frame {p} is followed by frame {f}")));
        }
        prev = Some(f);
        if map.len() != markers.len() {
            let missing: Vec<&str> = (0..markers.len()).filter(|k| !map.contains_key(k)).map(|k| markers[k].as_str()).collect();
            return Err(Error::parse(path, Some(format!("frame {f}, from line {line_no}")), format!("frame {f} lacks marker(s) {}", missing.join(", "))));
        }
        out.frames.push(f);
        out.positions.push((0..markers.len()).map(|k| map[&k]).collect());
    }
    Ok(out)
}

/// Writes marker trajectories as CSV (with a header), atomically.
pub fn write_marker_csv(path: impl AsRef<Path>, traj: &MarkerTrajectories) -> Result<()> {
    use std::fmt::Write;
    let mut s = String::from("frame,marker,x,y,z\n");
    for (f, row) in traj.frames.iter().zip(&traj.positions) {
        for (name, p) in traj.markers.iter().zip(row) {
            let _ = writeln!(s, "{f},{name},{},{},{}", p.x, p.y, p.z);
        }
    }
    super::write_atomic(path, s.as_bytes())
}

/// Reads every `.obj` file of a folder (sorted by file name: zero-pad frame numbers), each with
/// [`super::read_mesh`]. Returns (file name, mesh) pairs; an empty folder is an error.
pub fn read_obj_frames(dir: impl AsRef<Path>, limits: &Limits) -> Result<Vec<(String, Mesh)>> {
    let dir = dir.as_ref();
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut files: Vec<std::path::PathBuf> =
        rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file() && p.extension().is_some_and(|x| x.eq_ignore_ascii_case("obj"))).collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::input(display(dir), "the folder holds no .obj frames"));
    }
    files
        .into_iter()
        .map(|p| {
            let m = super::read_mesh(&p, limits)?;
            Ok((p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), m))
        })
        .collect()
}

/// The encoded PNG bytes of a mesh's texture, for [`super::GlbOptions::texture_png`]:
/// `Ok(None)` when the mesh has no texture or its file is missing (an OBJ whose MTL names a
/// texture that is not there), an error when the file is there but is not a PNG.
pub fn read_texture_png(texture: Option<&TextureRef>, limits: &Limits) -> Result<Option<Vec<u8>>> {
    const MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";
    match texture {
        None => Ok(None),
        Some(TextureRef::File(p)) => {
            if !p.is_file() {
                return Ok(None);
            }
            let bytes = read_limited(p, limits.max_file_bytes)?;
            if !bytes.starts_with(MAGIC) {
                return Err(Error::parse(p, None, "the texture is not a PNG file"));
            }
            Ok(Some(bytes))
        }
        Some(TextureRef::Embedded { bytes, .. }) => Ok(bytes.starts_with(MAGIC).then(|| bytes.clone())),
    }
}

/// The prior fit's similarity (source → target) of a `fr register` report (`report.json`:
/// `registration.basis_fit.target_from_source`; of an `fr expressions` report, its
/// `neutral_registration`'s), for retargeting with
/// [`crate::animation::ScaleMode::Prior`]. `Ok(None)`: the report is a registration's but it ran
/// no prior fit (`--no-prior`, `--mode seed`). The report's `registration.source_vertices` must be
/// `source_vertices`: a report of another source's registration is an error.
pub fn read_prior_pose(path: impl AsRef<Path>, source_vertices: usize) -> Result<Option<crate::rigid::Similarity>> {
    let path = path.as_ref();
    crate::animation::prior_pose_of_report(&super::read_json_value(path)?, source_vertices, path)
}

/// The registration's `report.json` beside a registered mesh, when there is one: what
/// [`ReportSource::Beside`] reads.
fn report_beside(mesh: &Path) -> Option<std::path::PathBuf> {
    mesh.parent().map(|d| d.join(super::output::REPORT)).filter(|p| p.is_file())
}

/// Where retargeting finds the registration's report ([`retarget_scaling`]).
#[derive(Debug, Clone, Copy)]
pub enum ReportSource<'a> {
    /// A file the user named: it must be usable.
    Named(&'a Path),
    /// `report.json` beside this registered mesh, when there is one: used when usable.
    Beside(&'a Path),
    /// A report in memory (e.g. a Python `Registration`'s): it must be usable.
    Text(&'a str),
    /// None (e.g. a registered mesh given as an array).
    Nothing,
}

impl ReportSource<'_> {
    /// The file [`retarget_scaling`] reads for `requested` (`None`: auto): the named report, or
    /// the one beside the registered mesh when there is one; none for the Jacobian or no
    /// scaling, nor for a report in memory. An input: no output may be written over it.
    pub fn file(&self, requested: Option<crate::animation::ScaleMode>) -> Option<std::path::PathBuf> {
        use crate::animation::ScaleMode;
        if matches!(requested, Some(ScaleMode::None | ScaleMode::Jacobian)) {
            return None;
        }
        match *self {
            ReportSource::Named(p) => Some(p.to_path_buf()),
            ReportSource::Beside(mesh) => report_beside(mesh),
            ReportSource::Text(_) | ReportSource::Nothing => None,
        }
    }
}

/// How a retargeting run maps displacements, once `auto` is resolved ([`retarget_scaling`]).
#[derive(Debug, Clone, Serialize)]
pub struct RetargetScaling {
    /// The mode used.
    pub mode: crate::animation::ScaleMode,
    /// What was asked for: "none", "jacobian", "prior" or "auto".
    pub requested: &'static str,
    /// The registration report the prior fit was read from, if any ("(in memory)" for a report
    /// given as text).
    pub registration_report: Option<String>,
    /// Why `auto` did not use the prior fit (`None` when it did, or when a mode was named).
    pub note: Option<String>,
    /// The prior fit's similarity, for [`crate::animation::ScaleMode::Prior`].
    #[serde(skip)]
    pub prior_pose: Option<crate::rigid::Similarity>,
}

/// Resolves the displacement mapping of retargeting: `requested` is a mode, or `None` for
/// `auto` — the prior fit's similarity when the registration's report has one, the Jacobian
/// otherwise (the note says why). A named or in-memory report, and the report of a requested
/// `Prior`, must be readable and hold a prior fit: anything else is an error naming the file.
pub fn retarget_scaling(requested: Option<crate::animation::ScaleMode>, report: ReportSource, source_vertices: usize) -> Result<RetargetScaling> {
    use crate::animation::ScaleMode;
    let plain =
        |mode, requested, note: Option<&str>| RetargetScaling { mode, requested, registration_report: None, note: note.map(str::to_string), prior_pose: None };
    let requested_name = match requested {
        Some(ScaleMode::None) => "none",
        Some(ScaleMode::Jacobian) => "jacobian",
        Some(ScaleMode::Prior) => "prior",
        None => "auto",
    };
    if let Some(m @ (ScaleMode::None | ScaleMode::Jacobian)) = requested {
        return Ok(plain(m, requested_name, None));
    }
    let memory = Path::new("(the registration's report, in memory)");
    let (label, pose, must) = match report {
        ReportSource::Named(p) => (p.display().to_string(), read_prior_pose(p, source_vertices), true),
        ReportSource::Text(t) => {
            let v = serde_json::from_str::<Value>(t).map_err(|e| super::json_error(memory, &e));
            (memory.display().to_string(), v.and_then(|v| crate::animation::prior_pose_of_report(&v, source_vertices, memory)), true)
        }
        ReportSource::Beside(mesh) => match report_beside(mesh) {
            Some(p) => (p.display().to_string(), read_prior_pose(&p, source_vertices), requested.is_some()),
            None if requested.is_some() => {
                return Err(Error::input(
                    mesh.display().to_string(),
                    "the prior scaling needs the registration's report: there is no report.json beside it (name one with --registration)",
                ));
            }
            None => return Ok(plain(ScaleMode::Jacobian, requested_name, Some("no registration report beside the registered mesh"))),
        },
        ReportSource::Nothing if requested.is_some() => {
            return Err(Error::input("retarget", "the prior scaling needs the registration's report, and none was given"));
        }
        ReportSource::Nothing => return Ok(plain(ScaleMode::Jacobian, requested_name, Some("no registration report was given"))),
    };
    let with_label = |s: RetargetScaling| RetargetScaling { registration_report: Some(label.clone()), ..s };
    match pose {
        Ok(Some(pose)) => Ok(with_label(RetargetScaling { prior_pose: Some(pose), ..plain(ScaleMode::Prior, requested_name, None) })),
        Ok(None) if requested.is_some() => {
            Err(Error::input(label.clone(), "the registration ran no prior fit (--no-prior or --mode seed): use the jacobian scaling"))
        }
        Ok(None) => Ok(with_label(plain(ScaleMode::Jacobian, requested_name, Some("the registration ran no prior fit")))),
        Err(e) if !must => {
            Ok(with_label(plain(ScaleMode::Jacobian, requested_name, Some(&format!("the report beside the registered mesh was not used: {e}")))))
        }
        Err(e) => Err(e),
    }
}
