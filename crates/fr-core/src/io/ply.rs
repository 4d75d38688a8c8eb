//! PLY (ascii, binary little endian, binary big endian) via `ply-rs-bw`.
//!
//! The header is read first; element counts are checked against [`Limits`] and against the
//! bytes left in the file before the body is read, element by element, straight into the mesh.

use std::io::{BufRead, BufReader, Seek};
use std::path::Path;

use glam::{DVec2, DVec3};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType};

use super::{Limits, check_limit, display};
use crate::mesh::{Mesh, UvChannel};
use crate::{Error, Result};

/// Property names accepted as texture coordinates, as (u, v) pairs.
const UV_NAMES: [(&str, &str); 4] = [("u", "v"), ("s", "t"), ("texture_u", "texture_v"), ("texture_s", "texture_t")];

/// One PLY element as read: only what fr uses.
#[derive(Default)]
struct Row {
    xyz: [f64; 3],
    uv: [f64; 2],
    list: Option<Vec<i64>>,
    list_is_float: bool,
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

fn int_list(p: Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListInt(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUInt(v) => v.into_iter().map(i64::from).collect(),
        _ => return None,
    })
}

impl PropertyAccess for Row {
    fn new() -> Self {
        Row::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let slot = match name {
            "x" => Some(&mut self.xyz[0]),
            "y" => Some(&mut self.xyz[1]),
            "z" => Some(&mut self.xyz[2]),
            "u" | "s" | "texture_u" | "texture_s" => Some(&mut self.uv[0]),
            "v" | "t" | "texture_v" | "texture_t" => Some(&mut self.uv[1]),
            _ => None,
        };
        if let Some(slot) = slot {
            if let Some(v) = scalar(&property) {
                *slot = v;
            }
            return PropertyAccessResult::Set;
        }
        if name == "vertex_indices" || name == "vertex_index" {
            match int_list(property) {
                Some(l) => self.list = Some(l),
                None => self.list_is_float = true,
            }
            return PropertyAccessResult::Set;
        }
        PropertyAccessResult::Ignored
    }
}

/// The first line of a message (`ply-rs-bw` appends the offending text and a parser dump on
/// further lines; fr's errors are one line).
fn first_line(msg: &str) -> String {
    msg.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("malformed PLY").to_string()
}

fn scalar_size(t: &ScalarType) -> u64 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// Fewest bytes one element can take in the body.
fn min_element_bytes(def: &ElementDef, encoding: &Encoding) -> u64 {
    match encoding {
        Encoding::Ascii => (2 * def.properties.len() as u64).max(1),
        _ => def
            .properties
            .values()
            .map(|p| match &p.data_type {
                PropertyType::Scalar(t) => scalar_size(t),
                PropertyType::List(count, _) => scalar_size(count),
            })
            .sum(),
    }
}

/// Checks a PLY header before any body is read: a `vertex` element with scalar `x y z`, counts
/// within `limits`, and enough bytes after the header (`remaining`) for what it declares.
/// Returns the vertex element, whether it has texture coordinates, and the face count.
fn check_header<'h>(path: &Path, header: &'h Header, limits: &Limits, remaining: u64) -> Result<(&'h ElementDef, bool, u64)> {
    let Some(vdef) = header.elements.get("vertex") else {
        return Err(Error::parse(path, Some("header".to_string()), "no `vertex` element"));
    };
    let max_v = limits.max_vertices.min(u32::MAX as u64 - 1);
    check_limit(path, "vertices", vdef.count as u64, max_v)?;
    for axis in ["x", "y", "z"] {
        match vdef.properties.get(axis).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(_)) => {}
            Some(PropertyType::List(..)) => {
                return Err(Error::parse(path, Some("header".to_string()), format!("vertex property `{axis}` is a list")));
            }
            None => {
                return Err(Error::parse(path, Some("header".to_string()), format!("vertex element has no `{axis}` property")));
            }
        }
    }
    let has_uv = UV_NAMES.iter().any(|(u, v)| {
        matches!(vdef.properties.get(*u).map(|p| &p.data_type), Some(PropertyType::Scalar(_)))
            && matches!(vdef.properties.get(*v).map(|p| &p.data_type), Some(PropertyType::Scalar(_)))
    });
    let face_count = header.elements.get("face").map_or(0, |f| f.count as u64);
    // Every face gives at least one triangle.
    check_limit(path, "faces", face_count, limits.max_triangles)?;
    let mut needed: u128 = 0;
    for (name, def) in &header.elements {
        let need = def.count as u128 * min_element_bytes(def, &header.encoding) as u128;
        needed += need;
        if needed > remaining as u128 {
            return Err(Error::parse(
                path,
                Some("header".to_string()),
                format!(
                    "the header declares {} `{name}` elements, needing at least {need} bytes, but only {remaining} bytes follow the header (truncated file?)",
                    def.count
                ),
            ));
        }
    }

    Ok((vdef, has_uv, face_count))
}

/// A face row's vertex indices (at least 3, each below `vertex_count`), or what is wrong.
fn face_indices(row: Row, vertex_count: usize) -> std::result::Result<Vec<u32>, String> {
    if row.list_is_float {
        return Err("face vertex indices are not integers".into());
    }
    let Some(list) = row.list else {
        return Err("face has no `vertex_indices` list".into());
    };
    if list.len() < 3 {
        return Err(format!("face has {} vertices, at least 3 needed", list.len()));
    }
    let mut idx = Vec::with_capacity(list.len());
    for &v in &list {
        if v < 0 || v >= vertex_count as i64 {
            return Err(format!("face uses vertex {v}, but there are {vertex_count} vertices"));
        }
        idx.push(v as u32);
    }
    Ok(idx)
}

pub(super) fn read_ply(path: &Path, limits: &Limits) -> Result<Mesh> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_dir() {
        return Err(Error::input(display(path), "is a directory, not a file"));
    }
    check_limit(path, "bytes", meta.len(), limits.max_file_bytes)?;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = Reader::new(BufReader::new(file));
    let parser = Parser::<Row>::new();
    let header = parser.read_header(&mut reader).map_err(|e| Error::parse(path, Some("header".to_string()), first_line(&e.to_string())))?;

    let body_start = reader.get_mut().stream_position().map_err(|e| Error::io(path, e))?;
    let (vdef, has_uv, face_count) = check_header(path, &header, limits, meta.len().saturating_sub(body_start))?;

    // Preallocate what the header announces, up to a few million (the counts were checked above).
    let cap = |n: u64| n.min(1 << 22) as usize;
    let mut positions: Vec<DVec3> = Vec::with_capacity(cap(vdef.count as u64));
    let mut coords: Vec<DVec2> = if has_uv { Vec::with_capacity(cap(vdef.count as u64)) } else { Vec::new() };
    let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(cap(face_count));
    let mut line = String::new();
    for (name, def) in &header.elements {
        for i in 0..def.count {
            let location = || Some(format!("element `{name}` {i} of {}", def.count));
            let row = match header.encoding {
                Encoding::Ascii => {
                    line.clear();
                    let n = reader.get_mut().read_line(&mut line).map_err(|e| Error::parse(path, location(), e.to_string()))?;
                    if n == 0 {
                        return Err(Error::parse(path, location(), "unexpected end of file (truncated body)"));
                    }
                    parser.read_ascii_element(&line, def)
                }
                Encoding::BinaryLittleEndian => parser.read_little_endian_element(reader.get_mut(), def),
                Encoding::BinaryBigEndian => parser.read_big_endian_element(reader.get_mut(), def),
            };
            let row = row.map_err(|e| {
                if e.kind() == std::io::ErrorKind::UnexpectedEof {
                    Error::parse(path, location(), "unexpected end of file (truncated body)")
                } else {
                    Error::parse(path, location(), first_line(&e.to_string()))
                }
            })?;
            match name.as_str() {
                "vertex" => {
                    positions.push(DVec3::from_array(row.xyz));
                    if has_uv {
                        coords.push(DVec2::from_array(row.uv));
                    }
                }
                "face" => {
                    let idx = face_indices(row, vdef.count).map_err(|m| Error::parse(path, location(), m))?;
                    check_limit(path, "triangles", (triangles.len() + idx.len() - 2) as u64, limits.max_triangles)?;
                    if let Some((&a, rest)) = idx.split_first() {
                        for w in rest.windows(2) {
                            triangles.push([a, w[0], w[1]]);
                        }
                    }
                }
                _ => {}
            }
        }
    }
    let uv = has_uv.then(|| UvChannel { coords, triangles: triangles.clone() });
    Ok(Mesh { positions, triangles, uv, texture: None })
}
