//! GLB writing with `gltf-json` as the document model.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use glam::DVec3;
use gltf_json as json;
use json::accessor::{ComponentType, GenericComponentType, Type};
use json::validation::{Checked, USize64};
use json::{Index, Root};
use serde_json::{Value, json};

use super::{display, write_atomic};
use crate::animation::MorphAnimation;
use crate::mesh::Mesh;
use crate::{Error, Result};

/// What [`write_glb`] adds to the geometry.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GlbOptions {
    /// Encoded PNG embedded as the base-colour texture (needs a mesh with UVs).
    pub texture_png: Option<Vec<u8>>,
    /// Morph targets: (name, position delta per *position* vertex of the mesh).
    pub morph_targets: Vec<(String, Vec<DVec3>)>,
    /// Animation of the morph weights (needs `morph_targets`; `weights[frame][target]`),
    /// written with linear interpolation.
    pub animation: Option<MorphAnimation>,
    /// Name of the mesh and its node (default `"mesh"`).
    pub name: Option<String>,
    /// Per-vertex quality of a fit, written as vertex attributes (see [`GlbQuality`]).
    pub quality: Option<GlbQuality>,
}

/// Per-vertex quality written by [`write_glb`], one value per *position* vertex of the mesh:
/// `_FR_CONFIDENCE` (SCALAR FLOAT), `_FR_PROVENANCE` (SCALAR UNSIGNED_BYTE, codes of
/// [`crate::quality::Provenance::code`]; each element padded to 4 bytes, byteStride 4, as
/// glTF requires of vertex attributes), and `COLOR_0` (VEC3 FLOAT, linear RGB: the confidence
/// [`crate::quality::confidence_color`]) when `colors` is set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GlbQuality {
    /// Confidence in [0, 1] per vertex.
    pub confidence: Vec<f32>,
    /// Provenance code per vertex.
    pub provenance: Vec<u8>,
    /// Also write `COLOR_0` from the confidence.
    pub colors: bool,
}

/// Writes `mesh` as a binary glTF (GLB) atomically.
///
/// Vertices are seam-split by unique (position, UV) pairs (ordered by UV index, so a mesh whose
/// UV coordinates each belong to one position reads back with the same UV indices), and
/// `mesh.extras.original_vertex_index` records each GLB vertex's position index so
/// [`super::read_mesh`] welds them back exactly. Written: POSITION (with min/max), NORMAL
/// (area-weighted vertex normals), TEXCOORD_0 (v flipped to glTF's v-down), u32 indices,
/// an optional embedded PNG base-colour texture, optional morph targets (POSITION deltas with
/// min/max; names in `mesh.extras.targetNames`) and an optional linear weights animation.
pub fn write_glb(path: impl AsRef<Path>, mesh: &Mesh, options: &GlbOptions) -> Result<()> {
    let path = path.as_ref();
    let bytes = glb_bytes(path, mesh, options)?;
    write_atomic(path, &bytes)
}

/// Buffer layout helper: appends 4-byte-aligned views.
struct Builder {
    root: Root,
    bin: Vec<u8>,
}

impl Builder {
    fn view(&mut self, data: &[u8], target: Option<json::buffer::Target>) -> Index<json::buffer::View> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(data);
        self.root.push(json::buffer::View {
            buffer: Index::new(0),
            byte_length: USize64::from(data.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Checked::Valid),
            extensions: None,
            extras: None,
        })
    }

    /// A vertex attribute of one byte per vertex, each padded to 4 bytes (byteStride 4: glTF
    /// requires vertex attribute elements aligned to 4 bytes).
    fn u8_attribute(&mut self, v: &[u8]) -> Index<json::Accessor> {
        let data: Vec<u8> = v.iter().flat_map(|&b| [b, 0, 0, 0]).collect();
        let view = self.view(&data, Some(json::buffer::Target::ArrayBuffer));
        self.root.buffer_views[view.value()].byte_stride = Some(json::buffer::Stride(4));
        let (lo, hi) = (v.iter().copied().min().unwrap_or(0), v.iter().copied().max().unwrap_or(0));
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(v.len()),
            component_type: Checked::Valid(GenericComponentType(ComponentType::U8)),
            extensions: None,
            extras: None,
            type_: Checked::Valid(Type::Scalar),
            min: Some(json!([lo])),
            max: Some(json!([hi])),
            name: None,
            normalized: false,
            sparse: None,
        })
    }

    fn accessor(
        &mut self,
        data: &[u8],
        count: usize,
        component: ComponentType,
        type_: Type,
        target: Option<json::buffer::Target>,
        min_max: Option<(Value, Value)>,
    ) -> Index<json::Accessor> {
        let view = self.view(data, target);
        let (min, max) = match min_max {
            Some((a, b)) => (Some(a), Some(b)),
            None => (None, None),
        };
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(count),
            component_type: Checked::Valid(GenericComponentType(component)),
            extensions: None,
            extras: None,
            type_: Checked::Valid(type_),
            min,
            max,
            name: None,
            normalized: false,
            sparse: None,
        })
    }

    fn vec3(&mut self, v: &[[f32; 3]], with_bounds: bool) -> Index<json::Accessor> {
        let bounds = with_bounds.then(|| {
            let mut lo = [f32::INFINITY; 3];
            let mut hi = [f32::NEG_INFINITY; 3];
            for p in v {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            (json!(lo), json!(hi))
        });
        let bytes: Vec<u8> = v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
        self.accessor(&bytes, v.len(), ComponentType::F32, Type::Vec3, Some(json::buffer::Target::ArrayBuffer), bounds)
    }
}

fn to_raw(v: &Value) -> json::Extras {
    serde_json::value::to_raw_value(v).ok()
}

/// Adds the [`GlbQuality`] attributes of the GLB vertices (`original`: their position indices).
fn add_quality(b: &mut Builder, attributes: &mut BTreeMap<Checked<json::mesh::Semantic>, Index<json::Accessor>>, q: &GlbQuality, original: &[u32]) {
    let conf: Vec<f32> = original.iter().map(|&p| q.confidence[p as usize]).collect();
    let (lo, hi) = conf.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, z), &c| (a.min(c), z.max(c)));
    let bytes: Vec<u8> = conf.iter().flat_map(|c| c.to_le_bytes()).collect();
    let bounds = (!conf.is_empty()).then(|| (json!([lo]), json!([hi])));
    let acc = b.accessor(&bytes, conf.len(), ComponentType::F32, Type::Scalar, Some(json::buffer::Target::ArrayBuffer), bounds);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Extras("FR_CONFIDENCE".into())), acc);
    let prov: Vec<u8> = original.iter().map(|&p| q.provenance[p as usize]).collect();
    let acc = b.u8_attribute(&prov);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Extras("FR_PROVENANCE".into())), acc);
    if q.colors {
        let colors: Vec<[f32; 3]> = conf.iter().map(|&c| crate::quality::confidence_color(f64::from(c))).collect();
        let acc = b.vec3(&colors, false);
        attributes.insert(Checked::Valid(json::mesh::Semantic::Colors(0)), acc);
    }
}

fn glb_bytes(path: &Path, mesh: &Mesh, options: &GlbOptions) -> Result<Vec<u8>> {
    let what = display(path);
    mesh.validate(&what)?;
    let bad = |m: String| Error::input(what.clone(), m);
    check_options(mesh, options, &bad)?;
    let n_targets = options.morph_targets.len();
    let SeamSplit { pairs, isolated, original, indices } = SeamSplit::new(mesh, &bad)?;
    let n_glb = original.len();
    let normals = mesh.vertex_normals();
    let pos_f32: Vec<[f32; 3]> = original.iter().map(|&p| mesh.positions[p as usize].as_vec3().to_array()).collect();
    let nrm_f32: Vec<[f32; 3]> = original
        .iter()
        .map(|&p| {
            let v = normals[p as usize];
            if v == DVec3::ZERO { [0.0, 0.0, 1.0] } else { v.as_vec3().normalize_or(glam::Vec3::Z).to_array() }
        })
        .collect();

    let mut b = Builder { root: Root::default(), bin: Vec::new() };
    b.root.asset.generator = Some(format!("fr-core {}", crate::VERSION));
    let mut attributes = BTreeMap::new();
    let pos_acc = b.vec3(&pos_f32, true);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Positions), pos_acc);
    let nrm_acc = b.vec3(&nrm_f32, false);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Normals), nrm_acc);
    if let Some(uv) = &mesh.uv {
        let bytes: Vec<u8> = pairs
            .iter()
            .map(|&(t, _)| uv.coords[t as usize])
            .chain(isolated.iter().map(|_| glam::DVec2::ZERO))
            .flat_map(|t| [t.x as f32, (1.0 - t.y) as f32])
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let acc = b.accessor(&bytes, n_glb, ComponentType::F32, Type::Vec2, Some(json::buffer::Target::ArrayBuffer), None);
        attributes.insert(Checked::Valid(json::mesh::Semantic::TexCoords(0)), acc);
    }
    if let Some(q) = &options.quality {
        add_quality(&mut b, &mut attributes, q, &original);
    }
    let idx_bytes: Vec<u8> = indices.iter().flat_map(|i| i.to_le_bytes()).collect();
    let idx_acc = b.accessor(&idx_bytes, indices.len(), ComponentType::U32, Type::Scalar, Some(json::buffer::Target::ElementArrayBuffer), None);

    let mut targets = Vec::with_capacity(n_targets);
    for (_, d) in &options.morph_targets {
        let v: Vec<[f32; 3]> = original.iter().map(|&p| d[p as usize].as_vec3().to_array()).collect();
        let acc = b.vec3(&v, true);
        targets.push(json::mesh::MorphTarget { positions: Some(acc), normals: None, tangents: None });
    }

    let material = options.texture_png.as_ref().map(|png| b.material(png));

    let mut extras = json!({ "original_vertex_index": original });
    if n_targets > 0 {
        extras["targetNames"] = json!(options.morph_targets.iter().map(|(name, _)| name.as_str()).collect::<Vec<_>>());
    }
    let name = options.name.clone().unwrap_or_else(|| "mesh".to_string());
    let mesh_index = b.root.push(json::Mesh {
        extensions: None,
        extras: to_raw(&extras),
        name: Some(name.clone()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: None,
            indices: Some(idx_acc),
            material,
            mode: Checked::Valid(json::mesh::Mode::Triangles),
            targets: (n_targets > 0).then_some(targets),
        }],
        weights: (n_targets > 0).then(|| vec![0.0; n_targets]),
    });
    let node = b.root.push(json::Node { mesh: Some(mesh_index), name: Some(name), ..Default::default() });
    let scene = b.root.push(json::Scene { extensions: None, extras: None, name: None, nodes: vec![node] });
    b.root.scene = Some(scene);

    if let Some(a) = &options.animation {
        b.animation(a, node, n_targets);
    }
    b.finish(&bad)
}

/// Checks the options against `mesh` before any work is done: morph targets one
/// finite delta per vertex; an animation with targets, increasing finite key times and one
/// finite weight per target and frame; a texture a PNG on a mesh with UVs.
fn check_options(mesh: &Mesh, options: &GlbOptions, bad: &dyn Fn(String) -> Error) -> Result<()> {
    let n = mesh.positions.len();
    for (name, d) in &options.morph_targets {
        if d.len() != n {
            return Err(bad(format!("morph target `{name}` has {} deltas for {n} vertices", d.len())));
        }
        if let Some(i) = d.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("morph target `{name}`: delta {i} is not finite")));
        }
    }
    let n_targets = options.morph_targets.len();
    if let Some(a) = &options.animation {
        if n_targets == 0 {
            return Err(bad("an animation needs morph targets".into()));
        }
        if a.times.is_empty() {
            return Err(bad(format!("animation `{}` has no key times", a.name)));
        }
        if a.weights.len() != a.times.len() {
            return Err(bad(format!("animation `{}`: {} weight frames for {} key times", a.name, a.weights.len(), a.times.len())));
        }
        if a.times.iter().any(|t| !t.is_finite() || *t < 0.0) {
            return Err(bad(format!("animation `{}`: key times must be finite and non-negative", a.name)));
        }
        if a.times.windows(2).any(|w| (w[1] as f32) <= (w[0] as f32)) {
            return Err(bad(format!("animation `{}`: key times must increase strictly (in f32)", a.name)));
        }
        for (f, w) in a.weights.iter().enumerate() {
            if w.len() != n_targets {
                return Err(bad(format!("animation `{}`: frame {f} has {} weights for {n_targets} targets", a.name, w.len())));
            }
            if w.iter().any(|x| !x.is_finite()) {
                return Err(bad(format!("animation `{}`: frame {f} has a non-finite weight", a.name)));
            }
        }
    }
    if let Some(q) = &options.quality {
        if q.confidence.len() != n || q.provenance.len() != n {
            return Err(bad(format!("quality attributes: {} confidences and {} provenance codes for {n} vertices", q.confidence.len(), q.provenance.len())));
        }
        if let Some(i) = q.confidence.iter().position(|c| !c.is_finite()) {
            return Err(bad(format!("quality attributes: confidence {i} is not finite")));
        }
    }
    if let Some(png) = &options.texture_png {
        if !png.starts_with(b"\x89PNG\r\n\x1a\n") {
            return Err(bad("texture_png is not a PNG (bad signature)".into()));
        }
        if mesh.uv.is_none() {
            return Err(bad("a texture needs a mesh with UVs".into()));
        }
    }
    Ok(())
}

/// The seam split: one GLB vertex per unique (position, uv) pair, ordered by uv index, then the
/// positions no triangle uses (kept, so the vertex count survives the round trip).
struct SeamSplit {
    /// (uv index, or position index without UVs; position index) per GLB vertex with a corner.
    pairs: Vec<(u32, u32)>,
    /// Positions no triangle uses.
    isolated: Vec<u32>,
    /// The position index of every GLB vertex.
    original: Vec<u32>,
    /// The triangles' GLB vertex indices.
    indices: Vec<u32>,
}

impl SeamSplit {
    fn new(mesh: &Mesh, bad: &dyn Fn(String) -> Error) -> Result<SeamSplit> {
        let n = mesh.positions.len();
        let mut pairs: Vec<(u32, u32)> = Vec::new(); // (uv index or position index, position index)
        let corner_pair = |f: usize, k: usize| -> (u32, u32) {
            let p = mesh.triangles[f][k];
            match &mesh.uv {
                Some(uv) => (uv.triangles[f][k], p),
                None => (p, p),
            }
        };
        for f in 0..mesh.triangles.len() {
            for k in 0..3 {
                pairs.push(corner_pair(f, k));
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        // Positions no triangle uses are kept too, so the vertex count survives the round trip.
        let mut used = vec![false; n];
        for &(_, p) in &pairs {
            used[p as usize] = true;
        }
        let isolated: Vec<u32> = (0..n as u32).filter(|&p| !used[p as usize]).collect();
        let vertex_of: HashMap<(u32, u32), u32> = pairs.iter().enumerate().map(|(i, &k)| (k, i as u32)).collect();
        let n_glb = pairs.len() + isolated.len();
        if n_glb > u32::MAX as usize {
            return Err(bad(format!("{n_glb} vertices after seam splitting: too many for a GLB")));
        }
        let original: Vec<u32> = pairs.iter().map(|&(_, p)| p).chain(isolated.iter().copied()).collect();
        let indices: Vec<u32> =
            (0..mesh.triangles.len()).flat_map(|f| (0..3).map(move |k| (f, k))).map(|(f, k)| vertex_of.get(&corner_pair(f, k)).copied().unwrap_or(0)).collect();
        Ok(SeamSplit { pairs, isolated, original, indices })
    }
}

impl Builder {
    /// A material with `png` as its base-colour texture (linear filtering, not metallic).
    fn material(&mut self, png: &[u8]) -> Index<json::Material> {
        let b = self;
        let view = b.view(png, None);
        let image = b.root.push(json::Image {
            buffer_view: Some(view),
            mime_type: Some(json::image::MimeType("image/png".to_string())),
            name: None,
            uri: None,
            extensions: None,
            extras: None,
        });
        let sampler = b.root.push(json::texture::Sampler {
            mag_filter: Some(Checked::Valid(json::texture::MagFilter::Linear)),
            min_filter: Some(Checked::Valid(json::texture::MinFilter::LinearMipmapLinear)),
            ..Default::default()
        });
        let texture = b.root.push(json::Texture { name: None, sampler: Some(sampler), source: image, extensions: None, extras: None });
        let mut m = json::Material::default();
        m.pbr_metallic_roughness.base_color_texture = Some(json::texture::Info { index: texture, tex_coord: 0, extensions: None, extras: None });
        m.pbr_metallic_roughness.metallic_factor = json::material::StrengthFactor(0.0);
        b.root.push(m)
    }

    /// The animation `a` of the `n_targets` morph weights of `node`.
    fn animation(&mut self, a: &MorphAnimation, node: Index<json::Node>, n_targets: usize) {
        let b = self;
        let times: Vec<f32> = a.times.iter().map(|&t| t as f32).collect();
        let t_bytes: Vec<u8> = times.iter().flat_map(|t| t.to_le_bytes()).collect();
        let (lo, hi) = (times.first().copied().unwrap_or(0.0), times.last().copied().unwrap_or(0.0));
        let input = b.accessor(&t_bytes, times.len(), ComponentType::F32, Type::Scalar, None, Some((json!([lo]), json!([hi]))));
        let w_bytes: Vec<u8> = a.weights.iter().flatten().flat_map(|&w| (w as f32).to_le_bytes()).collect();
        let output = b.accessor(&w_bytes, times.len() * n_targets, ComponentType::F32, Type::Scalar, None, None);
        b.root.push(json::Animation {
            extensions: None,
            extras: None,
            channels: vec![json::animation::Channel {
                sampler: Index::new(0),
                target: json::animation::Target { extensions: None, extras: None, node, path: Checked::Valid(json::animation::Property::MorphTargetWeights) },
                extensions: None,
                extras: None,
            }],
            name: Some(a.name.clone()),
            samplers: vec![json::animation::Sampler {
                extensions: None,
                extras: None,
                input,
                interpolation: Checked::Valid(json::animation::Interpolation::Linear),
                output,
            }],
        });
    }

    /// The GLB: the buffer padded and declared, the JSON serialised, both chunks assembled.
    fn finish(self, bad: &dyn Fn(String) -> Error) -> Result<Vec<u8>> {
        let mut b = self;
        while !b.bin.len().is_multiple_of(4) {
            b.bin.push(0);
        }
        b.root.push(json::Buffer { byte_length: USize64::from(b.bin.len()), name: None, uri: None, extensions: None, extras: None });
        let json_bytes = json::serialize::to_vec(&b.root).map_err(|e| bad(format!("cannot serialise glTF JSON: {e}")))?;
        if json_bytes.len() as u64 + b.bin.len() as u64 + 64 > u32::MAX as u64 {
            return Err(bad("the GLB would exceed 4 GiB".into()));
        }
        let glb = gltf::binary::Glb {
            header: gltf::binary::Header { magic: *b"glTF", version: 2, length: 0 },
            json: Cow::Owned(json_bytes),
            bin: Some(Cow::Owned(b.bin)),
        };
        glb.to_vec().map_err(|e| bad(format!("cannot assemble GLB: {e}")))
    }
}
