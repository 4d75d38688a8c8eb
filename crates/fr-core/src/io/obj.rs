//! Wavefront OBJ + MTL.
//!
//! The reader keeps the file's vertex order and its `vt` indices (the UV channel's own
//! triangles), merges every object and group into one mesh, fan-triangulates polygons, accepts
//! negative (relative) indices and `\` line continuations, and ignores normals, points and lines.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glam::{DVec2, DVec3};

use super::{Limits, check_limit, display, read_limited, write_atomic};
use crate::mesh::{Mesh, TextureRef, UvChannel};
use crate::{Error, Result};

/// A material for [`write_obj`] / [`write_mtl`]: a name and an optional diffuse texture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjMaterial {
    /// Material name (`newmtl` / `usemtl`); should not contain whitespace.
    pub name: String,
    /// Texture file for `map_Kd`, as written into the MTL (usually a file name relative to the
    /// MTL, e.g. `"face.png"`).
    pub texture_file: Option<String>,
}

pub(super) fn read_obj(path: &Path, limits: &Limits) -> Result<Mesh> {
    let bytes = read_limited(path, limits.max_file_bytes)?;
    let max_v = limits.max_vertices.min(u32::MAX as u64 - 1);
    let mut positions: Vec<DVec3> = Vec::new();
    let mut coords: Vec<DVec2> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut uv_triangles: Vec<[u32; 3]> = Vec::new();
    let mut all_faces_have_uv = true;
    let mut mtllibs: Vec<String> = Vec::new();
    let mut used_materials: Vec<String> = Vec::new();
    let mut corners: Vec<(u32, Option<u32>)> = Vec::new();

    let err = |line: usize, msg: String| Error::parse(path, Some(format!("line {line}")), msg);

    for (line_no, line) in LogicalLines::new(&bytes) {
        let content = line.split('#').next().unwrap_or("");
        let mut tokens = content.split_whitespace();
        let Some(keyword) = tokens.next() else { continue };
        match keyword {
            "v" => {
                let mut p = [0.0f64; 3];
                for (k, c) in p.iter_mut().enumerate() {
                    let t = tokens.next().ok_or_else(|| err(line_no, format!("`v` has {k} coordinates, expected 3")))?;
                    *c = t.parse().map_err(|_| err(line_no, format!("cannot read `{t}` as a vertex coordinate")))?;
                }
                check_limit(path, "vertices", positions.len() as u64 + 1, max_v)?;
                positions.push(DVec3::from_array(p));
            }
            "vt" => {
                let mut uv = [0.0f64; 2];
                let t = tokens.next().ok_or_else(|| err(line_no, "`vt` without coordinates".to_string()))?;
                uv[0] = t.parse().map_err(|_| err(line_no, format!("cannot read `{t}` as a texture coordinate")))?;
                if let Some(t) = tokens.next() {
                    uv[1] = t.parse().map_err(|_| err(line_no, format!("cannot read `{t}` as a texture coordinate")))?;
                }
                check_limit(path, "texture coordinates", coords.len() as u64 + 1, max_v)?;
                coords.push(DVec2::from_array(uv));
            }
            "f" | "fo" => {
                corners.clear();
                for t in tokens {
                    corners.push(face_corner(t, positions.len(), coords.len()).map_err(|m| err(line_no, m))?);
                }
                if corners.len() < 3 {
                    return Err(err(line_no, format!("face has {} corners, at least 3 needed", corners.len())));
                }
                let n_new = corners.len() as u64 - 2;
                check_limit(path, "triangles", triangles.len() as u64 + n_new, limits.max_triangles)?;
                let has_uv = corners.iter().all(|c| c.1.is_some());
                all_faces_have_uv &= has_uv;
                let (c0, rest) = (corners[0], &corners[1..]);
                for w in rest.windows(2) {
                    triangles.push([c0.0, w[0].0, w[1].0]);
                    if has_uv && all_faces_have_uv {
                        uv_triangles.push([c0.1.unwrap_or(0), w[0].1.unwrap_or(0), w[1].1.unwrap_or(0)]);
                    }
                }
            }
            "mtllib" => {
                let rest = content.trim_start().strip_prefix("mtllib").unwrap_or("").trim();
                if !rest.is_empty() {
                    mtllibs.push(rest.to_string());
                }
            }
            "usemtl" => {
                let rest = content.trim_start().strip_prefix("usemtl").unwrap_or("").trim();
                if !rest.is_empty() && !used_materials.iter().any(|m| m == rest) {
                    used_materials.push(rest.to_string());
                }
            }
            _ => {} // vn, vp, o, g, s, l, p, curves, …: not needed
        }
    }

    let uv = if all_faces_have_uv && !coords.is_empty() && !triangles.is_empty() { Some(UvChannel { coords, triangles: uv_triangles }) } else { None };
    let texture = find_texture(path, limits, &mtllibs, &used_materials);
    Ok(Mesh { positions, triangles, uv, texture })
}

/// One face corner `v[/vt[/vn]]` → (vertex, texture coordinate) indices, checked against the
/// `n_v` vertices and `n_vt` texture coordinates defined so far; the error message names it.
fn face_corner(t: &str, n_v: usize, n_vt: usize) -> std::result::Result<(u32, Option<u32>), String> {
    let mut parts = t.split('/');
    let v = parts.next().unwrap_or("");
    let vt = parts.next().filter(|s| !s.is_empty());
    let vi = resolve_index(v, n_v).map_err(|m| format!("face corner `{t}`: vertex {m}"))?;
    let ti = match vt {
        Some(s) => Some(resolve_index(s, n_vt).map_err(|m| format!("face corner `{t}`: texture coordinate {m}"))?),
        None => None,
    };
    Ok((vi, ti))
}

/// The logical lines of an OBJ file: physical lines (`\n`, an optional `\r` dropped) joined
/// where one ends in `\` (the continuation), each with the 1-based number of its first line.
struct LogicalLines<'a> {
    /// What follows the last physical line read (`None` after the last one).
    rest: Option<&'a [u8]>,
    /// The 0-based number of the next physical line.
    line: usize,
}

impl<'a> LogicalLines<'a> {
    fn new(bytes: &'a [u8]) -> LogicalLines<'a> {
        LogicalLines { rest: Some(bytes), line: 0 }
    }

    /// The next physical line (without its `\n`) and its 0-based number.
    fn physical(&mut self) -> Option<(usize, &'a [u8])> {
        let rest = self.rest?;
        let (raw, after) = match rest.iter().position(|&b| b == b'\n') {
            Some(i) => (&rest[..i], Some(&rest[i + 1..])),
            None => (rest, None),
        };
        self.rest = after;
        self.line += 1;
        Some((self.line - 1, raw))
    }
}

impl Iterator for LogicalLines<'_> {
    type Item = (usize, String);

    fn next(&mut self) -> Option<(usize, String)> {
        let mut logical = String::new();
        let mut start = None;
        while let Some((i, raw)) = self.physical() {
            let text = String::from_utf8_lossy(raw);
            let text = text.strip_suffix('\r').unwrap_or(&text);
            start.get_or_insert(i + 1);
            match text.strip_suffix('\\') {
                Some(head) if self.rest.is_some() => {
                    logical.push_str(head);
                    logical.push(' ');
                }
                Some(head) => {
                    logical.push_str(head);
                    break;
                }
                None => {
                    logical.push_str(text);
                    break;
                }
            }
        }
        start.map(|s| (s, logical))
    }
}

/// A 1-based (or negative, relative) OBJ index → 0-based, checked against `count` elements
/// defined so far.
fn resolve_index(s: &str, count: usize) -> std::result::Result<u32, String> {
    let i: i64 = s.parse().map_err(|_| format!("index `{s}` is not an integer"))?;
    let idx = if i > 0 {
        i - 1
    } else if i < 0 {
        count as i64 + i
    } else {
        return Err("index 0 is invalid (OBJ indices start at 1)".to_string());
    };
    if idx < 0 || idx >= count as i64 {
        return Err(format!("index {s} is out of range ({count} defined before this line)"));
    }
    Ok(idx as u32)
}

/// The `map_Kd` of the first used material that has one (or, without `usemtl`, of the first
/// material with one), resolved relative to the MTL file. Missing or unreadable MTL files mean
/// no texture.
fn find_texture(obj_path: &Path, limits: &Limits, mtllibs: &[String], used: &[String]) -> Option<TextureRef> {
    let dir = obj_path.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut materials: Vec<(String, PathBuf)> = Vec::new();
    for lib in mtllibs {
        // One file name with spaces, or several names separated by spaces.
        let whole = dir.join(lib.replace('\\', "/"));
        let files: Vec<PathBuf> = if whole.is_file() { vec![whole] } else { lib.split_whitespace().map(|s| dir.join(s.replace('\\', "/"))).collect() };
        for f in files {
            if let Ok(bytes) = read_limited(&f, limits.max_file_bytes) {
                let mtl_dir = f.parent().map(Path::to_path_buf).unwrap_or_default();
                for (name, tex) in parse_mtl(&bytes) {
                    materials.push((name, mtl_dir.join(tex.replace('\\', "/"))));
                }
            }
        }
    }
    let pick = if used.is_empty() { materials.first() } else { used.iter().find_map(|u| materials.iter().find(|(n, _)| n == u)) };
    pick.map(|(_, p)| TextureRef::File(p.clone()))
}

/// (material name, `map_Kd` file) for each material of an MTL that has a `map_Kd`.
fn parse_mtl(bytes: &[u8]) -> Vec<(String, String)> {
    let text = String::from_utf8_lossy(bytes);
    let mut out = Vec::new();
    let mut current: Option<String> = None;
    let mut index_of: HashMap<String, usize> = HashMap::new();
    for line in text.lines() {
        let line = line.trim();
        let mut tokens = line.split_whitespace();
        match tokens.next() {
            Some("newmtl") => current = Some(line["newmtl".len()..].trim().to_string()),
            Some(k) if k.eq_ignore_ascii_case("map_Kd") => {
                let Some(name) = current.clone() else { continue };
                let Some(file) = map_file_name(tokens.collect()) else { continue };
                match index_of.get(&name) {
                    Some(&i) => {
                        if let Some(e) = out.get_mut(i) {
                            *e = (name, file);
                        }
                    }
                    None => {
                        index_of.insert(name.clone(), out.len());
                        out.push((name, file));
                    }
                }
            }
            _ => {}
        }
    }
    out
}

/// The file name of a `map_*` statement after its options (`-o 0 0 0`, `-clamp on`, …).
fn map_file_name(tokens: Vec<&str>) -> Option<String> {
    let mut i = 0;
    while let Some(t) = tokens.get(i) {
        let args = match *t {
            "-blendu" | "-blendv" | "-cc" | "-clamp" | "-texres" | "-bm" | "-boost" | "-imfchan" | "-type" => 1,
            "-mm" => 2,
            "-o" | "-s" | "-t" => 3,
            _ => break,
        };
        i += 1;
        // Options take up to `args` arguments; numeric ones may be fewer (`-s 2`).
        let mut taken = 0;
        while taken < args {
            match tokens.get(i) {
                Some(a) if args == 1 || a.parse::<f64>().is_ok() => {
                    i += 1;
                    taken += 1;
                }
                _ => break,
            }
        }
    }
    let rest: Vec<&str> = tokens.get(i..).unwrap_or(&[]).to_vec();
    if rest.is_empty() { None } else { Some(rest.join(" ")) }
}

/// Writes `mesh` as OBJ, atomically: `v` lines (full `f64` precision, so positions read back
/// exactly), `vt` lines and `f a/ta b/tb c/tc` with the UV channel's own indices when the mesh
/// has UVs, else `f a b c`.
///
/// With a material, the OBJ names `mtllib <stem>.mtl` and `usemtl <name>`, and that MTL is
/// written beside it (as [`write_mtl`] does).
pub fn write_obj(path: impl AsRef<Path>, mesh: &Mesh, material: Option<&ObjMaterial>) -> Result<()> {
    let path = path.as_ref();
    mesh.validate(&display(path))?;
    let mut s = String::with_capacity(mesh.positions.len() * 40 + mesh.triangles.len() * 30 + 256);
    let _ = writeln!(s, "# written by fr-core {}", crate::VERSION);
    let mut mtl_path = None;
    if let Some(m) = material {
        check_material_name(path, m)?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "material".into());
        let mtl_name = format!("{stem}.mtl");
        let _ = writeln!(s, "mtllib {mtl_name}");
        mtl_path = Some(path.with_file_name(mtl_name));
    }
    for p in &mesh.positions {
        let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
    }
    if let Some(uv) = &mesh.uv {
        for t in &uv.coords {
            let _ = writeln!(s, "vt {} {}", t.x, t.y);
        }
    }
    if let Some(m) = material {
        let _ = writeln!(s, "usemtl {}", m.name);
    }
    match &mesh.uv {
        Some(uv) => {
            for (t, u) in mesh.triangles.iter().zip(&uv.triangles) {
                let _ = writeln!(s, "f {}/{} {}/{} {}/{}", t[0] + 1, u[0] + 1, t[1] + 1, u[1] + 1, t[2] + 1, u[2] + 1);
            }
        }
        None => {
            for t in &mesh.triangles {
                let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
            }
        }
    }
    if let (Some(m), Some(mp)) = (material, &mtl_path) {
        write_mtl(mp, m)?;
    }
    write_atomic(path, s.as_bytes())
}

/// Writes a one-material MTL file atomically (white diffuse, `map_Kd` when the material has a
/// texture).
pub fn write_mtl(path: impl AsRef<Path>, material: &ObjMaterial) -> Result<()> {
    let path = path.as_ref();
    check_material_name(path, material)?;
    let mut s = String::new();
    let _ = writeln!(s, "# written by fr-core {}", crate::VERSION);
    let _ = writeln!(s, "newmtl {}", material.name);
    s.push_str("Ka 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n");
    if let Some(t) = &material.texture_file {
        if t.trim().is_empty() || t.contains(['\n', '\r']) {
            return Err(Error::input(display(path), format!("invalid texture file name {t:?}")));
        }
        let _ = writeln!(s, "map_Kd {t}");
    }
    write_atomic(path, s.as_bytes())
}

fn check_material_name(path: &Path, m: &ObjMaterial) -> Result<()> {
    if m.name.is_empty() || m.name.chars().any(char::is_whitespace) {
        return Err(Error::input(display(path), format!("material name {:?} must be non-empty and contain no whitespace", m.name)));
    }
    Ok(())
}
