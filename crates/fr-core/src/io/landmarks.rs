//! Landmark JSON files.
//!
//! fr's own format (see DESIGN.md):
//! - source: `{"landmarks": [{"name": "nose_tip", "vertex": 1234}, …]}`
//! - target: `{"landmarks": [{"name": "nose_tip", "position": [x, y, z], "triangle": 5, "barycentric": [a, b, c]}, …]}`
//!   (`triangle` and `barycentric` optional)
//!
//! Also read transparently (detected by their keys), naming landmarks `ibug_NN`:
//! - iBUG vertex lists: `{"ibug68_index": [...], "vertex_indices": [...]}` (`ibug68_index`
//!   optional: then the indices are 0, 1, 2, …), as in the shared data's `source_landmarks.json`
//!   and `ict_face/landmarks_ibug68.json`;
//! - iBUG point lists: `{"ibug68_index": [...], "points": [[x, y, z], …]}` (same rule), as in
//!   `target_landmarks.json` and `lee_perry_smith/landmarks_approx.json`.
//!
//! Checked here: JSON syntax (with line and column), types, an empty list, duplicate names,
//! non-finite coordinates. Vertex and triangle ranges are checked against a mesh elsewhere.

use std::collections::HashSet;
use std::path::Path;

use serde_json::Value;

use super::{display, read_json_value, write_json};
use crate::landmarks::{SourceLandmark, TargetLandmark};
use crate::{Error, Result};

/// `ibug_NN` names from an optional `ibug68_index` array, for `n` entries.
fn ibug_names(path: &Path, v: &Value, n: usize) -> Result<Vec<String>> {
    match v.get("ibug68_index") {
        None => Ok((0..n).map(|i| format!("ibug_{i:02}")).collect()),
        Some(ix) => {
            let arr = ix.as_array().ok_or_else(|| Error::parse(path, Some("ibug68_index".into()), "expected an array of integers"))?;
            if arr.len() != n {
                return Err(Error::landmarks(display(path), format!("{} entries in `ibug68_index` but {n} landmarks", arr.len())));
            }
            arr.iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_u64()
                        .map(|k| format!("ibug_{k:02}"))
                        .ok_or_else(|| Error::parse(path, Some(format!("ibug68_index[{i}]")), format!("expected a non-negative integer, found {x}")))
                })
                .collect()
        }
    }
}

/// Deserialises `landmarks[i]` one by one, so an error says which entry is wrong.
fn entries<T: serde::de::DeserializeOwned>(path: &Path, list: &Value) -> Result<Vec<T>> {
    let arr = list.as_array().ok_or_else(|| Error::parse(path, Some("landmarks".into()), "expected an array"))?;
    arr.iter()
        .enumerate()
        .map(|(i, e)| serde_json::from_value(e.clone()).map_err(|err| Error::parse(path, Some(format!("landmarks[{i}]")), err.to_string())))
        .collect()
}

fn check_names<'a>(path: &Path, names: impl Iterator<Item = &'a str>) -> Result<()> {
    let mut seen = HashSet::new();
    let mut n = 0;
    for name in names {
        n += 1;
        if name.is_empty() {
            return Err(Error::landmarks(display(path), "a landmark has an empty name"));
        }
        if !seen.insert(name) {
            return Err(Error::landmarks(display(path), format!("duplicate landmark name `{name}`")));
        }
    }
    if n == 0 {
        return Err(Error::landmarks(display(path), "no landmarks"));
    }
    Ok(())
}

/// Reads source landmarks (vertex ids): fr's `{"landmarks": [{"name", "vertex"}]}` or an iBUG
/// `vertex_indices` list (names `ibug_NN`).
pub fn read_source_landmarks(path: impl AsRef<Path>) -> Result<Vec<SourceLandmark>> {
    let path = path.as_ref();
    source_landmarks_from_json(&read_json_value(path)?, path)
}

/// Source landmarks from the JSON of a landmark file (as [`read_source_landmarks`] reads it);
/// `path` names it in errors.
pub fn source_landmarks_from_json(v: &serde_json::Value, path: &Path) -> Result<Vec<SourceLandmark>> {
    let out: Vec<SourceLandmark> = if let Some(list) = v.get("landmarks") {
        entries(path, list)?
    } else if let Some(vi) = v.get("vertex_indices") {
        let arr = vi.as_array().ok_or_else(|| Error::parse(path, Some("vertex_indices".into()), "expected an array of vertex ids"))?;
        let names = ibug_names(path, v, arr.len())?;
        arr.iter()
            .zip(names)
            .enumerate()
            .map(|(i, (x, name))| {
                let vertex = x
                    .as_u64()
                    .and_then(|k| u32::try_from(k).ok())
                    .ok_or_else(|| Error::parse(path, Some(format!("vertex_indices[{i}]")), format!("expected a vertex id, found {x}")))?;
                Ok(SourceLandmark { name, vertex })
            })
            .collect::<Result<_>>()?
    } else {
        return Err(Error::parse(path, None, "not a source landmark file: expected a `landmarks` or `vertex_indices` key"));
    };
    check_names(path, out.iter().map(|l| l.name.as_str()))?;
    Ok(out)
}

/// Reads target landmarks (positions): fr's `{"landmarks": [{"name", "position", …}]}` or an
/// iBUG `points` list (names `ibug_NN`).
pub fn read_target_landmarks(path: impl AsRef<Path>) -> Result<Vec<TargetLandmark>> {
    let path = path.as_ref();
    target_landmarks_from_json(&read_json_value(path)?, path)
}

/// Target landmarks from the JSON of a landmark file (as [`read_target_landmarks`] reads it);
/// `path` names it in errors.
pub fn target_landmarks_from_json(v: &serde_json::Value, path: &Path) -> Result<Vec<TargetLandmark>> {
    let out: Vec<TargetLandmark> = if let Some(list) = v.get("landmarks") {
        entries(path, list)?
    } else if let Some(pts) = v.get("points") {
        let arr = pts.as_array().ok_or_else(|| Error::parse(path, Some("points".into()), "expected an array of [x, y, z]"))?;
        let names = ibug_names(path, v, arr.len())?;
        arr.iter()
            .zip(names)
            .enumerate()
            .map(|(i, (p, name))| {
                let position: [f64; 3] =
                    serde_json::from_value(p.clone()).map_err(|e| Error::parse(path, Some(format!("points[{i}]")), format!("expected [x, y, z]: {e}")))?;
                Ok(TargetLandmark { name, position, triangle: None, barycentric: None })
            })
            .collect::<Result<_>>()?
    } else {
        return Err(Error::parse(path, None, "not a target landmark file: expected a `landmarks` or `points` key"));
    };
    check_target(path, &out)?;
    Ok(out)
}

fn check_target(path: &Path, lms: &[TargetLandmark]) -> Result<()> {
    check_names(path, lms.iter().map(|l| l.name.as_str()))?;
    for l in lms {
        if !l.position.iter().all(|x| x.is_finite()) {
            return Err(Error::landmarks(display(path), format!("landmark `{}` has a non-finite position", l.name)));
        }
        if let Some(b) = l.barycentric
            && !b.iter().all(|x| x.is_finite())
        {
            return Err(Error::landmarks(display(path), format!("landmark `{}` has non-finite barycentric coordinates", l.name)));
        }
    }
    Ok(())
}

#[derive(serde::Serialize)]
struct File<'a, T> {
    landmarks: &'a [T],
}

/// Writes target landmarks in fr's format (pretty JSON), atomically. The same checks as on
/// reading apply (names unique and non-empty, coordinates finite).
pub fn write_target_landmarks(path: impl AsRef<Path>, landmarks: &[TargetLandmark]) -> Result<()> {
    let path = path.as_ref();
    check_target(path, landmarks)?;
    write_json(path, &File { landmarks })
}

/// Writes source landmarks in fr's format (pretty JSON), atomically.
pub fn write_source_landmarks(path: impl AsRef<Path>, landmarks: &[SourceLandmark]) -> Result<()> {
    let path = path.as_ref();
    check_names(path, landmarks.iter().map(|l| l.name.as_str()))?;
    write_json(path, &File { landmarks })
}
