//! glTF 2.0 / GLB reading.
//!
//! The JSON is parsed with `gltf-json` (serde only); everything after that — GLB chunks,
//! accessors, buffer views, sparse accessors, node graphs — is read here with every index and
//! byte range checked, because the `gltf` crate's own readers panic on malformed files (a
//! truncated GLB header, an out-of-range POSITION accessor index, a short buffer view).

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{DMat3, DMat4, DQuat, DVec2, DVec3};
use gltf_json as json;
use json::accessor::{ComponentType, GenericComponentType, Type};
use json::mesh::{Mode, Semantic};
use json::validation::Checked;
use serde_json::Value;

use super::{Limits, check_limit, display, read_limited};
use crate::animation::MorphAnimation;
use crate::mesh::{Mesh, TextureRef, UvChannel};
use crate::{Error, Result};

/// The morph targets of a glTF file, on the welded position vertices [`super::read_mesh`] gives.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MorphSet {
    /// Target names (`mesh.extras.targetNames`; `target_<k>` when absent).
    pub names: Vec<String>,
    /// Position deltas: `deltas[target][vertex]`, one per welded position vertex, in the same
    /// order (and the same node transform, linear part) as the mesh `read_mesh` returns.
    pub deltas: Vec<Vec<DVec3>>,
    /// The first animation driving these targets' weights, if any.
    pub animation: Option<MorphAnimation>,
}

/// Reads the morph targets (and their first weights animation) of a glTF / GLB file.
///
/// Deltas are given per *welded* position vertex, matching the vertex order of
/// [`super::read_mesh`] on the same file. Cubic-spline animations give their key values
/// (tangents dropped); `STEP` and `LINEAR` are returned as stored.
pub fn read_glb_morph_targets(path: impl AsRef<Path>, limits: &Limits) -> Result<MorphSet> {
    let path = path.as_ref();
    let bytes = read_limited(path, limits.max_file_bytes)?;
    let doc = Doc::parse(path, &bytes, limits)?;
    let loaded = doc.load(true)?;
    loaded.mesh.validate(&display(path))?;
    let Some((names, deltas, morph_nodes)) = loaded.morph else {
        return Err(Error::input(display(path), "the file has no morph targets"));
    };
    let animation = doc.morph_animation(&morph_nodes, names.len())?;
    Ok(MorphSet { names, deltas, animation })
}

/// Reads a source's linear shape basis (identity modes or expression blendshapes) from the
/// morph targets of a glTF / GLB file whose welded vertices are the source's, in order: one mode
/// per morph target, deltas in the file's units (checked against `vertices`).
pub fn read_shape_basis(path: impl AsRef<Path>, vertices: usize, limits: &Limits) -> Result<crate::basis::ShapeBasis> {
    let path = path.as_ref();
    let set = read_glb_morph_targets(path, limits)?;
    let basis = crate::basis::ShapeBasis { names: set.names, deltas: set.deltas };
    basis.validate(vertices, &display(path))?;
    Ok(basis)
}

/// [`read_glb_morph_targets`] with [`Limits::default`].
pub fn read_glb_morph_targets_default(path: impl AsRef<Path>) -> Result<MorphSet> {
    read_glb_morph_targets(path, &Limits::default())
}

pub(super) fn read_gltf_mesh(path: &Path, limits: &Limits) -> Result<Mesh> {
    let bytes = read_limited(path, limits.max_file_bytes)?;
    let doc = Doc::parse(path, &bytes, limits)?;
    Ok(doc.load(false)?.mesh)
}

/// Splits a GLB into its JSON and BIN chunks, checking the header and every chunk length.
pub(super) fn split_glb<'b>(path: &Path, bytes: &'b [u8]) -> Result<(&'b [u8], Option<&'b [u8]>)> {
    let at = |offset: usize, m: String| Error::parse(path, Some(format!("byte {offset}")), m);
    let u32_at = |o: usize| bytes.get(o..o + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    if bytes.len() < 12 {
        return Err(at(0, format!("truncated GLB: {} bytes, but the GLB header alone is 12", bytes.len())));
    }
    if bytes.get(0..4) != Some(b"glTF".as_slice()) {
        return Err(at(0, "not a GLB file (magic is not `glTF`)".into()));
    }
    let version = u32_at(4).unwrap_or(0);
    if version != 2 {
        return Err(at(4, format!("GLB version {version}; only version 2 is supported")));
    }
    let length = u32_at(8).unwrap_or(0) as usize;
    if length > bytes.len() {
        return Err(at(8, format!("the GLB header declares {length} bytes, but the file has only {} (truncated?)", bytes.len())));
    }
    if length < 20 {
        return Err(at(8, format!("the GLB header declares {length} bytes: too short for a JSON chunk")));
    }
    let mut offset = 12usize;
    let mut chunk = 0usize;
    let mut json_chunk: Option<&[u8]> = None;
    let mut bin_chunk: Option<&[u8]> = None;
    while offset < length {
        if length - offset < 8 {
            return Err(at(offset, format!("truncated chunk header: {} bytes left, 8 needed", length - offset)));
        }
        let clen = u32_at(offset).unwrap_or(0) as usize;
        let ctype = bytes.get(offset + 4..offset + 8).unwrap_or(&[]);
        let start = offset + 8;
        let end = start
            .checked_add(clen)
            .filter(|&e| e <= length)
            .ok_or_else(|| at(offset, format!("chunk {chunk} declares {clen} bytes, but only {} remain in the file", length - start)))?;
        let data = bytes.get(start..end).unwrap_or(&[]);
        match ctype {
            b"JSON" if chunk == 0 => json_chunk = Some(data),
            b"JSON" => return Err(at(offset, "a second JSON chunk".into())),
            _ if chunk == 0 => return Err(at(offset, "the first chunk is not JSON".into())),
            b"BIN\0" if bin_chunk.is_none() => bin_chunk = Some(data),
            b"BIN\0" => return Err(at(offset, "a second BIN chunk".into())),
            _ => {} // unknown chunk types are skipped, as the spec says
        }
        offset = end;
        chunk += 1;
    }
    let json_chunk = json_chunk.ok_or_else(|| at(12, "no JSON chunk".into()))?;
    Ok((json_chunk, bin_chunk))
}

/// A parsed glTF document with its buffers loaded.
struct Doc<'b> {
    path: &'b Path,
    dir: PathBuf,
    limits: Limits,
    root: json::Root,
    buffers: Vec<Cow<'b, [u8]>>,
    /// Bytes of JSON and buffers read: a bound for data-less accessors.
    input_bytes: u64,
}

/// What [`Doc::load`] gathers.
struct Loaded {
    mesh: Mesh,
    morph: Option<MorphParts>,
}

/// Target names, deltas per welded vertex, and the nodes whose meshes carry the targets.
type MorphParts = (Vec<String>, Vec<Vec<DVec3>>, Vec<usize>);

/// One triangle primitive, read.
struct Prim {
    positions: Vec<DVec3>,
    uv: Option<Vec<DVec2>>,
    triangles: Vec<[u32; 3]>,
    targets: Vec<Vec<DVec3>>,
    texture: Option<TextureRef>,
}

impl<'b> Doc<'b> {
    fn parse(path: &'b Path, bytes: &'b [u8], limits: &Limits) -> Result<Doc<'b>> {
        let is_glb = bytes.starts_with(b"glTF") || path.extension().is_some_and(|e| e.eq_ignore_ascii_case("glb"));
        let (json_bytes, bin) = if is_glb { split_glb(path, bytes)? } else { (bytes, None) };
        let root: json::Root = json::deserialize::from_slice(json_bytes).map_err(|e| {
            let mut err = super::json_error(path, &e);
            if let Error::Parse { message, .. } = &mut err {
                *message = format!("invalid glTF JSON: {message}");
            }
            err
        })?;
        for ext in &root.extensions_required {
            if ext.contains("draco") || ext.contains("meshopt") {
                return Err(Error::input(display(path), format!("requires the extension {ext}, which fr does not support")));
            }
        }
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let mut doc = Doc { path, dir, limits: *limits, root, buffers: Vec::new(), input_bytes: json_bytes.len() as u64 };
        let mut buffers = Vec::with_capacity(doc.root.buffers.len().min(1024));
        for (i, b) in doc.root.buffers.iter().enumerate() {
            let declared = b.byte_length.0;
            let data: Cow<'b, [u8]> = match &b.uri {
                None => match (i, bin) {
                    (0, Some(bin)) => Cow::Borrowed(bin),
                    _ => return Err(doc.err(format!("buffer {i} has no uri and is not the GLB's BIN chunk"))),
                },
                Some(uri) => Cow::Owned(doc.load_uri(uri, &format!("buffer {i}"))?.1),
            };
            if (data.len() as u64) < declared {
                return Err(doc.err(format!("buffer {i} declares {declared} bytes, but only {} are present", data.len())));
            }
            let data = match data {
                Cow::Borrowed(d) => Cow::Borrowed(d.get(..declared as usize).unwrap_or(d)),
                Cow::Owned(mut d) => {
                    d.truncate(declared as usize);
                    Cow::Owned(d)
                }
            };
            buffers.push(data);
        }
        doc.input_bytes += buffers.iter().map(|b| b.len() as u64).sum::<u64>();
        doc.buffers = buffers;
        Ok(doc)
    }

    fn err(&self, message: impl Into<String>) -> Error {
        Error::parse(self.path, None, message)
    }

    /// Loads a buffer or image URI: `data:` (base64 or percent-encoded) or a relative file.
    /// Returns (MIME type if a data URI names one, bytes).
    fn load_uri(&self, uri: &str, what: &str) -> Result<(Option<String>, Vec<u8>)> {
        if let Some(rest) = uri.strip_prefix("data:") {
            let Some((head, payload)) = rest.split_once(',') else {
                return Err(self.err(format!("{what}: malformed data: URI (no comma)")));
            };
            let (mime, b64) = match head.strip_suffix(";base64") {
                Some(m) => (m, true),
                None => (head, false),
            };
            let bytes =
                if b64 { base64_decode(payload).ok_or_else(|| self.err(format!("{what}: invalid base64 in data: URI")))? } else { percent_decode(payload) };
            let mime = mime.split(';').next().filter(|m| !m.is_empty()).map(str::to_string);
            return Ok((mime, bytes));
        }
        if uri.contains("://") {
            return Err(self.err(format!("{what}: external URI `{uri}` is not supported (only relative file paths)")));
        }
        let rel = String::from_utf8_lossy(&percent_decode(uri)).into_owned();
        let file = self.dir.join(rel);
        let bytes = read_limited(&file, self.limits.max_file_bytes).map_err(|e| self.err(format!("{what}: cannot load `{uri}`: {e}")))?;
        Ok((None, bytes))
    }

    /// The bytes of buffer view `index` and its stride.
    fn view(&self, index: usize, what: &str) -> Result<(&[u8], Option<usize>)> {
        let v = self.root.buffer_views.get(index).ok_or_else(|| self.err(format!("{what}: buffer view {index} does not exist")))?;
        let b = v.buffer.value();
        let buf = self.buffers.get(b).ok_or_else(|| self.err(format!("buffer view {index}: buffer {b} does not exist")))?;
        let off = v.byte_offset.map_or(0, |o| o.0);
        let len = v.byte_length.0;
        let data = off
            .checked_add(len)
            .and_then(|end| buf.get(usize::try_from(off).ok()?..usize::try_from(end).ok()?))
            .ok_or_else(|| self.err(format!("buffer view {index} (bytes {off}..{}) lies outside buffer {b} ({} bytes)", off.saturating_add(len), buf.len())))?;
        Ok((data, v.byte_stride.map(|s| s.0)))
    }

    /// Reads accessor `index` as `f64`s (normalised integers converted per the spec), flat,
    /// `count × dims`. Returns (values, dims). `max_count` bounds the element count; `expect`
    /// is the count it must have, checked before anything is allocated.
    fn accessor(&self, index: usize, what: &str, expect: Option<usize>, max_count: u64) -> Result<(Vec<f64>, usize)> {
        let acc = self.root.accessors.get(index).ok_or_else(|| self.err(format!("{what}: accessor {index} does not exist")))?;
        let what = format!("{what} (accessor {index})");
        let comp = match acc.component_type {
            Checked::Valid(GenericComponentType(c)) => c,
            Checked::Invalid => return Err(self.err(format!("{what}: invalid componentType"))),
        };
        let dims = match acc.type_ {
            Checked::Valid(Type::Scalar) => 1,
            Checked::Valid(Type::Vec2) => 2,
            Checked::Valid(Type::Vec3) => 3,
            Checked::Valid(Type::Vec4) => 4,
            Checked::Valid(_) => return Err(self.err(format!("{what}: matrix accessors are not supported here"))),
            Checked::Invalid => return Err(self.err(format!("{what}: invalid type"))),
        };
        if let Some(e) = expect
            && acc.count.0 != e as u64
        {
            return Err(self.err(format!("{what}: {} elements, expected {e}", acc.count.0)));
        }
        check_limit(self.path, &format!("{what} elements"), acc.count.0, max_count)?;
        if acc.buffer_view.is_none() {
            // Zeros (plus sparse values): the count is all the file says, so bound it by the
            // size of the input rather than let a few bytes demand gigabytes.
            check_limit(self.path, &format!("{what} elements without a bufferView"), acc.count.0, self.input_bytes.max(1 << 16))?;
        }
        let count = acc.count.0 as usize;
        let csize = comp.size();
        let elem = csize * dims;
        // The bytes the count needs are checked against the buffer view before the output is
        // allocated, so a small file cannot make it allocate for a count it does not hold.
        let view = match acc.buffer_view {
            Some(vi) => {
                let (data, stride) = self.view(vi.value(), &what)?;
                let stride = stride.unwrap_or(elem);
                if stride < elem {
                    return Err(self.err(format!("{what}: byteStride {stride} is smaller than an element ({elem} bytes)")));
                }
                let off = acc.byte_offset.map_or(0, |o| o.0) as u128;
                if count > 0 {
                    let need = off + stride as u128 * (count as u128 - 1) + elem as u128;
                    if need > data.len() as u128 {
                        return Err(self.err(format!("{what}: {count} elements need {need} bytes, but its buffer view has {}", data.len())));
                    }
                }
                Some((data, stride, off as usize))
            }
            None => None,
        };
        let mut out = vec![0.0f64; count * dims];
        if let Some((data, stride, off)) = view
            && count > 0
        {
            for (i, dst) in out.chunks_exact_mut(dims).enumerate() {
                let base = off + i * stride;
                let src = data.get(base..base + elem).unwrap_or(&[]);
                decode(comp, acc.normalized, src, dst);
            }
        }
        if let Some(sparse) = &acc.sparse {
            let sc = sparse.count.0;
            if sc > count as u64 {
                return Err(self.err(format!("{what}: sparse count {sc} exceeds the accessor count {count}")));
            }
            let sc = sc as usize;
            let icomp = match sparse.indices.component_type {
                Checked::Valid(json::accessor::IndexComponentType(c @ (ComponentType::U8 | ComponentType::U16 | ComponentType::U32))) => c,
                _ => return Err(self.err(format!("{what}: invalid sparse index componentType"))),
            };
            let (idata, _) = self.view(sparse.indices.buffer_view.value(), &what)?;
            let (vdata, _) = self.view(sparse.values.buffer_view.value(), &what)?;
            let ioff = sparse.indices.byte_offset.0 as u128;
            let voff = sparse.values.byte_offset.0 as u128;
            if ioff + (sc * icomp.size()) as u128 > idata.len() as u128 || voff + (sc * elem) as u128 > vdata.len() as u128 {
                return Err(self.err(format!("{what}: sparse indices or values lie outside their buffer views")));
            }
            let (ioff, voff) = (ioff as usize, voff as usize);
            for k in 0..sc {
                let ib = idata.get(ioff + k * icomp.size()..ioff + (k + 1) * icomp.size()).unwrap_or(&[]);
                let mut t = [0.0];
                decode(icomp, false, ib, &mut t);
                let target = t[0] as usize;
                let dst = out
                    .get_mut(target * dims..(target + 1) * dims)
                    .ok_or_else(|| self.err(format!("{what}: sparse index {target} is out of range ({count} elements)")))?;
                let vb = vdata.get(voff + k * elem..voff + (k + 1) * elem).unwrap_or(&[]);
                decode(comp, acc.normalized, vb, dst);
            }
        }
        Ok((out, dims))
    }

    /// An accessor that must have `dims` components and `count` elements (when given).
    fn accessor_exact(&self, index: usize, what: &str, dims: usize, count: Option<usize>, max_count: u64) -> Result<Vec<f64>> {
        let (v, d) = self.accessor(index, what, count, max_count)?;
        if d != dims {
            return Err(self.err(format!("{what} (accessor {index}): {d} components, expected {dims}")));
        }
        if let Some(c) = count
            && v.len() != c * dims
        {
            return Err(self.err(format!("{what} (accessor {index}): {} elements, expected {c}", v.len() / dims)));
        }
        Ok(v)
    }

    /// Mesh instances of the default scene: (mesh index, world matrix, node index).
    fn instances(&self) -> Result<Vec<(usize, DMat4, Option<usize>)>> {
        let nodes = &self.root.nodes;
        let roots: Vec<usize> = if let Some(s) = self.root.scene {
            let scene = self.root.scenes.get(s.value()).ok_or_else(|| self.err(format!("the default scene {} does not exist", s.value())))?;
            scene.nodes.iter().map(|n| n.value()).collect()
        } else if let Some(scene) = self.root.scenes.first() {
            scene.nodes.iter().map(|n| n.value()).collect()
        } else {
            let mut is_child = vec![false; nodes.len()];
            for n in nodes {
                for c in n.children.iter().flatten() {
                    if let Some(f) = is_child.get_mut(c.value()) {
                        *f = true;
                    }
                }
            }
            (0..nodes.len()).filter(|&i| !is_child[i]).collect()
        };
        let mut out = Vec::new();
        let mut visited = vec![false; nodes.len()];
        let mut stack: Vec<(usize, DMat4)> = roots.into_iter().rev().map(|r| (r, DMat4::IDENTITY)).collect();
        while let Some((ni, parent)) = stack.pop() {
            let node = nodes.get(ni).ok_or_else(|| self.err(format!("node {ni} does not exist")))?;
            // A node reached twice (a cycle, or two parents) is invalid glTF: read it once.
            if std::mem::replace(&mut visited[ni], true) {
                continue;
            }
            let world = parent * local_transform(node);
            if let Some(m) = node.mesh {
                out.push((m.value(), world, Some(ni)));
            }
            for c in node.children.iter().flatten().rev() {
                stack.push((c.value(), world));
            }
        }
        if out.is_empty() {
            out = (0..self.root.meshes.len()).map(|m| (m, DMat4::IDENTITY, None)).collect();
        }
        Ok(out)
    }

    /// Reads one primitive if it is made of triangles (`None` for points and lines).
    fn primitive(&self, mi: usize, pi: usize, p: &json::mesh::Primitive, want_targets: bool, budget: u64) -> Result<Option<Prim>> {
        let mode = match p.mode {
            Checked::Valid(m) => m,
            Checked::Invalid => return Err(self.err(format!("mesh {mi} primitive {pi}: invalid mode"))),
        };
        if !matches!(mode, Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan) {
            return Ok(None);
        }
        let what = format!("mesh {mi} primitive {pi}");
        let pos_index = p.attributes.get(&Checked::Valid(Semantic::Positions)).ok_or_else(|| self.err(format!("{what}: no POSITION attribute")))?;
        let pos = self.accessor_exact(pos_index.value(), &format!("{what} POSITION"), 3, None, budget)?;
        let n = pos.len() / 3;
        let positions: Vec<DVec3> = pos.chunks_exact(3).map(|c| DVec3::new(c[0], c[1], c[2])).collect();
        let uv = match p.attributes.get(&Checked::Valid(Semantic::TexCoords(0))) {
            Some(a) => {
                let t = self.accessor_exact(a.value(), &format!("{what} TEXCOORD_0"), 2, Some(n), budget)?;
                Some(t.chunks_exact(2).map(|c| DVec2::new(c[0], 1.0 - c[1])).collect())
            }
            None => None,
        };
        let max_idx = self.limits.max_triangles.saturating_mul(3);
        let indices: Vec<u32> = match p.indices {
            Some(ia) => {
                let acc = self.root.accessors.get(ia.value());
                if let Some(acc) = acc {
                    let ok = matches!(acc.component_type, Checked::Valid(GenericComponentType(ComponentType::U8 | ComponentType::U16 | ComponentType::U32)));
                    if !ok || acc.normalized {
                        return Err(self.err(format!("{what}: indices must be unsigned integers")));
                    }
                }
                let v = self.accessor_exact(ia.value(), &format!("{what} indices"), 1, None, max_idx)?;
                let mut out = Vec::with_capacity(v.len());
                for x in v {
                    if x >= n as f64 {
                        return Err(self.err(format!("{what}: index {x} is out of range ({n} vertices)")));
                    }
                    out.push(x as u32);
                }
                out
            }
            None => (0..n as u32).collect(),
        };
        let mut triangles = Vec::with_capacity(indices.len() / 3);
        match mode {
            Mode::Triangles => {
                for t in indices.chunks_exact(3) {
                    triangles.push([t[0], t[1], t[2]]);
                }
            }
            Mode::TriangleStrip => {
                for (i, w) in indices.windows(3).enumerate() {
                    let t = if i % 2 == 0 { [w[0], w[1], w[2]] } else { [w[1], w[0], w[2]] };
                    if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                        triangles.push(t);
                    }
                }
            }
            _ => {
                if let Some((&a, rest)) = indices.split_first() {
                    for w in rest.windows(2) {
                        triangles.push([a, w[0], w[1]]);
                    }
                }
            }
        }
        let mut targets = Vec::new();
        if want_targets {
            let n_t = p.targets.as_ref().map_or(0, Vec::len) as u64;
            check_limit(self.path, &format!("{what} morph target values (targets × vertices)"), n_t.saturating_mul(n as u64), self.limits.max_morph_values)?;
            for (ti, t) in p.targets.iter().flatten().enumerate() {
                let d = match t.positions {
                    Some(a) => self
                        .accessor_exact(a.value(), &format!("{what} morph target {ti} POSITION"), 3, Some(n), budget)?
                        .chunks_exact(3)
                        .map(|c| DVec3::new(c[0], c[1], c[2]))
                        .collect(),
                    None => vec![DVec3::ZERO; n],
                };
                targets.push(d);
            }
        }
        let texture = self.texture(p)?;
        Ok(Some(Prim { positions, uv, triangles, targets, texture }))
    }

    /// The base-colour texture of a primitive's material.
    fn texture(&self, p: &json::mesh::Primitive) -> Result<Option<TextureRef>> {
        let Some(mi) = p.material else { return Ok(None) };
        let mat = self.root.materials.get(mi.value()).ok_or_else(|| self.err(format!("material {} does not exist", mi.value())))?;
        let Some(info) = &mat.pbr_metallic_roughness.base_color_texture else { return Ok(None) };
        let ti = info.index.value();
        let tex = self.root.textures.get(ti).ok_or_else(|| self.err(format!("texture {ti} does not exist")))?;
        let ii = tex.source.value();
        let Some(img) = self.root.images.get(ii) else {
            return Err(self.err(format!("texture {ti}: image {ii} does not exist")));
        };
        let mime_of = |bytes: &[u8], declared: Option<String>| {
            declared.unwrap_or_else(|| {
                if bytes.starts_with(b"\x89PNG") {
                    "image/png".to_string()
                } else if bytes.starts_with(&[0xFF, 0xD8]) {
                    "image/jpeg".to_string()
                } else {
                    "application/octet-stream".to_string()
                }
            })
        };
        if let Some(bv) = img.buffer_view {
            let (data, _) = self.view(bv.value(), &format!("image {ii}"))?;
            let mime = mime_of(data, img.mime_type.as_ref().map(|m| m.0.clone()));
            return Ok(Some(TextureRef::Embedded { mime, bytes: data.to_vec() }));
        }
        match &img.uri {
            Some(uri) if uri.starts_with("data:") => {
                let (mime, bytes) = self.load_uri(uri, &format!("image {ii}"))?;
                let mime = mime_of(&bytes, mime.or_else(|| img.mime_type.as_ref().map(|m| m.0.clone())));
                Ok(Some(TextureRef::Embedded { mime, bytes }))
            }
            Some(uri) => {
                if uri.contains("://") {
                    return Err(self.err(format!("image {ii}: external URI `{uri}` is not supported")));
                }
                let rel = String::from_utf8_lossy(&percent_decode(uri)).into_owned();
                Ok(Some(TextureRef::File(self.dir.join(rel))))
            }
            None => Err(self.err(format!("image {ii} has neither a bufferView nor a uri"))),
        }
    }

    /// Reads every triangle primitive of every mesh instance into one welded mesh.
    fn load(&self, want_targets: bool) -> Result<Loaded> {
        let max_v = self.limits.max_vertices.min(u32::MAX as u64 - 1);
        let mut positions: Vec<DVec3> = Vec::new();
        let mut faces = Faces { triangles: Vec::new(), coords: Vec::new(), uv_triangles: Vec::new(), all_uv: true };
        let mut texture: Option<TextureRef> = None;
        let mut glb_vertices: u64 = 0;
        // Per target, per welded vertex; grown instance by instance.
        let mut n_targets: Option<usize> = None;
        let mut deltas: Vec<Vec<DVec3>> = Vec::new();
        let mut names: Option<Vec<String>> = None;
        let mut morph_nodes: Vec<usize> = Vec::new();

        for (mi, world, node) in self.instances()? {
            let mesh = self.root.meshes.get(mi).ok_or_else(|| self.err(format!("mesh {mi} does not exist")))?;
            let mut prims = Vec::new();
            for (pi, p) in mesh.primitives.iter().enumerate() {
                let budget = max_v.saturating_sub(glb_vertices);
                if let Some(prim) = self.primitive(mi, pi, p, want_targets, budget)? {
                    glb_vertices += prim.positions.len() as u64;
                    check_limit(self.path, "vertices", glb_vertices, max_v)?;
                    prims.push(prim);
                }
            }
            if prims.is_empty() {
                continue;
            }
            // Welding: original_vertex_index when it fits, else bit-identical positions.
            let total: usize = prims.iter().map(|p| p.positions.len()).sum();
            let extras = parse_extras(&mesh.extras);
            let (weld, n_welded) = match original_index(extras.as_ref(), total) {
                Some(w) => w,
                None => weld_by_position(prims.iter().flat_map(|p| p.positions.iter())),
            };
            let base = positions.len();
            check_limit(self.path, "vertices", (base + n_welded) as u64, max_v)?;
            let lin = DMat3::from_mat4(world);
            let flip = world.determinant() < 0.0;
            let identity = world == DMat4::IDENTITY;
            positions.extend(first_per_welded(&prims, &weld, n_welded, |p, v| {
                let x = p.positions[v];
                if identity { x } else { world.transform_point3(x) }
            }));

            // Morph targets of this instance.
            let counts: Vec<usize> = prims.iter().map(|p| p.targets.len()).collect();
            let t_here = counts.iter().copied().max().unwrap_or(0);
            if want_targets && t_here > 0 {
                if counts.iter().any(|&c| c != 0 && c != t_here) {
                    return Err(self.err(format!("mesh {mi}: primitives have different numbers of morph targets")));
                }
                match n_targets {
                    None => {
                        n_targets = Some(t_here);
                        deltas = vec![vec![DVec3::ZERO; base]; t_here];
                    }
                    Some(t) if t != t_here => {
                        return Err(self.err(format!("mesh {mi} has {t_here} morph targets, another mesh has {t}: cannot combine them")));
                    }
                    Some(_) => {}
                }
                if names.is_none() {
                    names = target_names(extras.as_ref(), t_here);
                }
                if let Some(n) = node {
                    morph_nodes.push(n);
                }
            }
            if let Some(t) = n_targets {
                check_limit(
                    self.path,
                    "morph target values (targets × vertices)",
                    (t as u64).saturating_mul((base + n_welded) as u64),
                    self.limits.max_morph_values,
                )?;
                for (ti, d) in deltas.iter_mut().enumerate().take(t) {
                    d.extend(first_per_welded(&prims, &weld, n_welded, |p, v| {
                        let delta = p.targets.get(ti).and_then(|tv| tv.get(v)).copied().unwrap_or(DVec3::ZERO);
                        if identity { delta } else { lin * delta }
                    }));
                }
            }

            let mut offset = 0usize;
            for p in &prims {
                faces.add(p, &weld[offset.min(weld.len())..], base as u32, flip);
                check_limit(self.path, "triangles", faces.triangles.len() as u64, self.limits.max_triangles)?;
                offset += p.positions.len();
                if texture.is_none() {
                    texture = p.texture.clone();
                }
            }
        }
        let Faces { triangles, coords, uv_triangles, all_uv } = faces;
        let uv = (all_uv && !coords.is_empty()).then_some(UvChannel { coords, triangles: uv_triangles });
        let morph = n_targets.map(|t| {
            let names = names.unwrap_or_else(|| (0..t).map(|k| format!("target_{k}")).collect());
            (names, deltas, morph_nodes)
        });
        Ok(Loaded { mesh: Mesh { positions, triangles, uv, texture }, morph })
    }

    /// The first animation channel driving the weights of one of `nodes`.
    fn morph_animation(&self, nodes: &[usize], n_targets: usize) -> Result<Option<MorphAnimation>> {
        use json::animation::{Interpolation, Property};
        let max = self.limits.max_vertices;
        for (ai, anim) in self.root.animations.iter().enumerate() {
            for ch in &anim.channels {
                if ch.target.path != Checked::Valid(Property::MorphTargetWeights) || !nodes.contains(&ch.target.node.value()) {
                    continue;
                }
                let si = ch.sampler.value();
                let s = anim.samplers.get(si).ok_or_else(|| self.err(format!("animation {ai}: sampler {si} does not exist")))?;
                let what = format!("animation {ai}");
                let times = self.accessor_exact(s.input.value(), &format!("{what} input"), 1, None, max)?;
                let out = self.accessor_exact(s.output.value(), &format!("{what} output"), 1, None, max)?;
                let cubic = s.interpolation == Checked::Valid(Interpolation::CubicSpline);
                let per_frame = if cubic { 3 * n_targets } else { n_targets };
                if per_frame == 0 || out.len() != times.len() * per_frame {
                    return Err(self.err(format!("{what}: {} output values for {} key times and {n_targets} targets", out.len(), times.len())));
                }
                let weights =
                    out.chunks_exact(per_frame).map(|f| if cubic { f.get(n_targets..2 * n_targets).unwrap_or(&[]).to_vec() } else { f.to_vec() }).collect();
                let name = anim.name.clone().unwrap_or_else(|| format!("animation_{ai}"));
                return Ok(Some(MorphAnimation { name, times, weights }));
            }
        }
        Ok(None)
    }
}

/// Decodes one element's components from little-endian bytes (zeros where `src` is short).
/// The triangles and texture coordinates of the primitives read so far.
struct Faces {
    triangles: Vec<[u32; 3]>,
    coords: Vec<DVec2>,
    uv_triangles: Vec<[u32; 3]>,
    /// Every primitive so far had texture coordinates.
    all_uv: bool,
}

impl Faces {
    /// Adds primitive `p`'s triangles: corner `i` becomes welded vertex `base + weld[i]` (0 when
    /// `weld` is short), winding flipped with `flip` (a mirroring transform).
    fn add(&mut self, p: &Prim, weld: &[u32], base: u32, flip: bool) {
        let uv_base = self.coords.len() as u32;
        match &p.uv {
            Some(uv) if self.all_uv => self.coords.extend_from_slice(uv),
            _ => self.all_uv = false,
        }
        for t in &p.triangles {
            let w = |i: u32| weld.get(i as usize).map_or(0, |&w| w + base);
            let mut tri = [w(t[0]), w(t[1]), w(t[2])];
            let mut uvt = [t[0] + uv_base, t[1] + uv_base, t[2] + uv_base];
            if flip {
                tri.swap(1, 2);
                uvt.swap(1, 2);
            }
            self.triangles.push(tri);
            if self.all_uv {
                self.uv_triangles.push(uvt);
            }
        }
    }
}

/// One value per welded vertex: `value(primitive, vertex)` of the first primitive vertex welded
/// to it (`weld` maps the instance's primitive vertices, in order, to welded ids), zero where
/// none is.
fn first_per_welded(prims: &[Prim], weld: &[u32], n_welded: usize, value: impl Fn(&Prim, usize) -> DVec3) -> Vec<DVec3> {
    let mut out: Vec<Option<DVec3>> = vec![None; n_welded];
    let mut k = 0usize;
    for p in prims {
        for v in 0..p.positions.len() {
            if let Some(slot) = weld.get(k).and_then(|&w| out.get_mut(w as usize))
                && slot.is_none()
            {
                *slot = Some(value(p, v));
            }
            k += 1;
        }
    }
    out.into_iter().map(|x| x.unwrap_or(DVec3::ZERO)).collect()
}

fn decode(comp: ComponentType, normalized: bool, src: &[u8], dst: &mut [f64]) {
    let size = comp.size();
    for (k, d) in dst.iter_mut().enumerate() {
        let b = src.get(k * size..(k + 1) * size).unwrap_or(&[]);
        let mut a = [0u8; 4];
        for (x, y) in a.iter_mut().zip(b) {
            *x = *y;
        }
        *d = match comp {
            ComponentType::F32 => f32::from_le_bytes(a) as f64,
            ComponentType::U32 => u32::from_le_bytes(a) as f64,
            ComponentType::U8 => {
                let v = a[0] as f64;
                if normalized { v / 255.0 } else { v }
            }
            ComponentType::I8 => {
                let v = a[0] as i8 as f64;
                if normalized { (v / 127.0).max(-1.0) } else { v }
            }
            ComponentType::U16 => {
                let v = u16::from_le_bytes([a[0], a[1]]) as f64;
                if normalized { v / 65535.0 } else { v }
            }
            ComponentType::I16 => {
                let v = i16::from_le_bytes([a[0], a[1]]) as f64;
                if normalized { (v / 32767.0).max(-1.0) } else { v }
            }
        };
    }
}

fn local_transform(node: &json::Node) -> DMat4 {
    if let Some(m) = node.matrix {
        return DMat4::from_cols_array(&m.map(f64::from));
    }
    let t = node.translation.unwrap_or([0.0; 3]).map(f64::from);
    let s = node.scale.unwrap_or([1.0; 3]).map(f64::from);
    let r = node.rotation.map_or([0.0, 0.0, 0.0, 1.0], |q| q.0).map(f64::from);
    let q = DQuat::from_xyzw(r[0], r[1], r[2], r[3]);
    let q = if q.is_finite() && q.length() > 0.0 { q.normalize() } else { DQuat::IDENTITY };
    DMat4::from_scale_rotation_translation(DVec3::from_array(s), q, DVec3::from_array(t))
}

fn parse_extras(extras: &json::Extras) -> Option<Value> {
    extras.as_ref().and_then(|raw| serde_json::from_str(raw.get()).ok())
}

/// `extras.original_vertex_index` as a weld map, if it has one entry per vertex, holds
/// non-negative integers, and uses every index from 0 to its maximum.
fn original_index(extras: Option<&Value>, total: usize) -> Option<(Vec<u32>, usize)> {
    let arr = extras?.get("original_vertex_index")?.as_array()?;
    if arr.len() != total || total == 0 {
        return None;
    }
    let mut map = Vec::with_capacity(total);
    for v in arr {
        let i = v.as_u64()?;
        if i >= total as u64 {
            return None;
        }
        map.push(i as u32);
    }
    let n = *map.iter().max()? as usize + 1;
    let mut seen = vec![false; n];
    for &i in &map {
        seen[i as usize] = true;
    }
    seen.iter().all(|&s| s).then_some((map, n))
}

/// Welds bit-identical positions (−0 and +0 alike), numbering them by first occurrence.
fn weld_by_position<'a>(positions: impl Iterator<Item = &'a DVec3>) -> (Vec<u32>, usize) {
    let mut ids: HashMap<[u64; 3], u32> = HashMap::new();
    let mut map = Vec::new();
    for p in positions {
        let key = [(p.x + 0.0).to_bits(), (p.y + 0.0).to_bits(), (p.z + 0.0).to_bits()];
        let next = ids.len() as u32;
        map.push(*ids.entry(key).or_insert(next));
    }
    (map, ids.len())
}

/// `extras.targetNames` if it is an array of `n` strings.
fn target_names(extras: Option<&Value>, n: usize) -> Option<Vec<String>> {
    let arr = extras?.get("targetNames")?.as_array()?;
    if arr.len() != n {
        return None;
    }
    arr.iter().map(|v| v.as_str().map(str::to_string)).collect()
}

fn percent_decode(s: &str) -> Vec<u8> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%'
            && let Some(v) = b.get(i + 1..i + 3).and_then(|h| std::str::from_utf8(h).ok()).and_then(|h| u8::from_str_radix(h, 16).ok())
        {
            out.push(v);
            i += 3;
            continue;
        }
        out.push(b[i]);
        i += 1;
    }
    out
}

/// Standard base64 (padding optional, whitespace ignored); `None` on any other character.
fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3 + 3);
    let mut acc = 0u32;
    let mut bits = 0u32;
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' => break,
            b' ' | b'\n' | b'\r' | b'\t' => continue,
            _ => return None,
        } as u32;
        acc = (acc << 6) | v;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Some(out)
}
