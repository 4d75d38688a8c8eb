//! Offscreen wgpu renderer: draws a [`Scene`] into its own colour + depth texture.
//!
//! Usable headless ([`Gpu::headless`], [`SceneRenderer::render_to_image`]) and inside egui: the
//! app renders into [`SceneRenderer::color_view`] and shows it with
//! `egui_wgpu::Renderer::register_native_texture` (egui's own render pass has no depth
//! attachment, so the 3-D view cannot be drawn there directly).
//!
//! Drawing: smooth-shaded meshes (two-sided headlight, per-vertex normals) with depth, coloured
//! per [`Shading`]: the layer colour, its texture (sRGB, bilinear, OBJ v flipped to wgpu's
//! top-left origin; vertices are split where a vertex has several UVs), or the heatmap's
//! per-vertex colours on the fitted mesh; opaque
//! layers first, then translucent ones without depth writes; an optional wireframe overlay
//! (line list, pulled slightly towards the camera); landmark markers as small octahedra
//! (target landmarks red, the fitted mesh's landmark vertices blue, the selected one yellow).

use std::collections::HashMap;

use bytemuck::{Pod, Zeroable};
use glam::{DVec3, Mat4, Vec3};
use wgpu::util::DeviceExt;

use crate::camera::Camera;
use crate::scene::{Layer, Scene, Shading};

/// Colour format of the offscreen target (egui's own textures use the same).
pub const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
/// Depth format.
pub const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Background colour (linear).
pub const BACKGROUND: wgpu::Color = wgpu::Color { r: 0.02, g: 0.025, b: 0.035, a: 1.0 };

/// A device and queue with what adapter they run on.
pub struct Gpu {
    /// Device.
    pub device: wgpu::Device,
    /// Queue.
    pub queue: wgpu::Queue,
    /// The adapter (name, backend, device type).
    pub info: wgpu::AdapterInfo,
}

impl Gpu {
    /// A device with no window: backends from `WGPU_BACKEND` (default: all). Err when no adapter
    /// exists (e.g. no Mesa Vulkan driver installed).
    pub fn headless() -> Result<Gpu, String> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| format!("no graphics adapter: {e}"))?;
        let info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("fr-viewer headless"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| format!("cannot open the graphics device {}: {e}", info.name))?;
        Ok(Gpu { device, queue, info })
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    pos: [f32; 3],
    normal: [f32; 3],
    color: [f32; 4],
    uv: [f32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Uniforms {
    view_proj: [[f32; 4]; 4],
    color: [f32; 4],
    light: [f32; 4],
    /// Eye position (xyz).
    eye: [f32; 4],
    /// x: pull towards the eye (world units), y: 1 = shaded, 0 = flat colour, z: 1 = textured.
    params: [f32; 4],
}

const SHADER: &str = r#"
struct U { view_proj: mat4x4<f32>, color: vec4<f32>, light: vec4<f32>, eye: vec4<f32>, params: vec4<f32> };
@group(0) @binding(0) var<uniform> u: U;
@group(1) @binding(0) var tex: texture_2d<f32>;
@group(1) @binding(1) var samp: sampler;
struct VIn { @location(0) pos: vec3<f32>, @location(1) normal: vec3<f32>, @location(2) color: vec4<f32>, @location(3) uv: vec2<f32> };
struct VOut { @builtin(position) clip: vec4<f32>, @location(0) normal: vec3<f32>, @location(1) color: vec4<f32>, @location(2) uv: vec2<f32> };
@vertex fn vs(v: VIn) -> VOut {
    var o: VOut;
    var p = v.pos;
    let to_eye = u.eye.xyz - p;
    if (u.params.x > 0.0 && dot(to_eye, to_eye) > 0.0) { p = p + normalize(to_eye) * u.params.x; }
    o.clip = u.view_proj * vec4<f32>(p, 1.0);
    o.normal = v.normal;
    o.color = v.color * u.color;
    o.uv = v.uv;
    return o;
}
@fragment fn fs(i: VOut, @builtin(front_facing) ff: bool) -> @location(0) vec4<f32> {
    let texel = textureSample(tex, samp, i.uv);
    var base = i.color;
    if (u.params.z > 0.5) { base = vec4<f32>(base.rgb * texel.rgb, base.a); }
    if (u.params.y < 0.5) { return base; }
    let l = normalize(u.light.xyz);
    var n = l;
    if (dot(i.normal, i.normal) > 1e-12) { n = normalize(i.normal); }
    if (!ff) { n = -n; }
    let diff = max(dot(n, l), 0.0);
    let h = normalize(l + l);
    let spec = pow(max(dot(n, h), 0.0), 40.0) * 0.15;
    return vec4<f32>(base.rgb * (0.22 + 0.78 * diff) + vec3<f32>(spec), base.a);
}
"#;

/// Least pull towards the eye per layer, as a fraction of the framed scene's diagonal: the
/// fitted mesh lies *on* the scan after refinement, so it is drawn at least 0.1 % of the
/// diagonal nearer the camera to win the depth test where the two coincide instead of
/// z-fighting.
fn layer_pull(layer: Layer) -> f32 {
    match layer {
        Layer::Fitted => 1e-3,
        _ => 0.0,
    }
}

/// The fitted layer's pull is also at least this many times the scene's measured gap between
/// the scan and the fitted surface ([`Scene::layer_gap_abs`], how far the scan's noise pokes
/// out of the fit where they coincide): a fit that lies on the scan's smooth
/// underlying surface, under a noisy scan, or whose chords cut under a curved scan, is drawn
/// whole instead of speckled by the scan's bumps. Where the scan still shows through, the fit
/// lies farther behind it than the scan's own noise.
const GAP_PULL: f32 = 1.5;

/// Most pull of the fitted layer, as a fraction of the framed scene's diagonal: a fit that lies
/// farther behind the scan than that (a misfit, not noise) lets the scan show.
const MAX_PULL: f32 = 5e-3;

/// Pull of a layer in world units for a framed diagonal `diag`.
fn pull_abs(scene: &Scene, layer: Layer, diag: f32) -> f32 {
    let least = layer_pull(layer) * diag;
    if layer == Layer::Fitted { least.max((GAP_PULL * scene.layer_gap_abs as f32).min(MAX_PULL * diag)) } else { least }
}

/// Pull of the wireframe overlay, same units.
const WIRE_PULL: f32 = 2e-3;

/// Colouring of the fitted mesh in an upload: (shading, heatmap geometry version or quality
/// length, range bits).
type HeatKey = (Shading, u64, u64);

/// (geometry version, landmark positions, selection, camera origin, heatmap colouring) of an upload.
type UploadKey = (u64, Vec<[f64; 3]>, Option<usize>, DVec3, Option<HeatKey>);

/// How a mesh's GPU vertices come from its vertices: one per distinct (vertex, UV corner) pair.
struct Corners {
    /// Mesh vertex of each GPU vertex.
    vertex: Vec<u32>,
    /// Texture coordinate of each GPU vertex (wgpu convention, v down).
    uv: Vec<[f32; 2]>,
    /// Triangles over the GPU vertices.
    triangles: Vec<[u32; 3]>,
}

impl Corners {
    fn of(mesh: &fr_core::Mesh) -> Corners {
        let Some(uv) = mesh.uv.as_ref().filter(|uv| uv.triangles.len() == mesh.triangles.len()) else {
            return Corners { vertex: (0..mesh.positions.len() as u32).collect(), uv: vec![[0.0; 2]; mesh.positions.len()], triangles: mesh.triangles.clone() };
        };
        let mut index: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.positions.len() * 2);
        let (mut vertex, mut uvs) = (Vec::new(), Vec::new());
        let triangles = mesh
            .triangles
            .iter()
            .zip(&uv.triangles)
            .map(|(t, ut)| {
                std::array::from_fn(|k| {
                    *index.entry((t[k], ut[k])).or_insert_with(|| {
                        vertex.push(t[k]);
                        let c = uv.coords.get(ut[k] as usize).copied().unwrap_or_default();
                        uvs.push([c.x as f32, 1.0 - c.y as f32]);
                        (vertex.len() - 1) as u32
                    })
                })
            })
            .collect();
        Corners { vertex, uv: uvs, triangles }
    }

    fn vertices(&self, mesh: &fr_core::Mesh, positions: &[DVec3], origin: DVec3, colors: Option<&[[f32; 4]]>) -> Vec<Vertex> {
        let normals = mesh.vertex_normals_at(positions);
        self.vertex
            .iter()
            .zip(&self.uv)
            .map(|(&v, &uv)| {
                let v = v as usize;
                Vertex {
                    pos: (positions[v] - origin).as_vec3().to_array(),
                    normal: normals[v].as_vec3().to_array(),
                    color: colors.and_then(|c| c.get(v).copied()).unwrap_or([1.0; 4]),
                    uv,
                }
            })
            .collect()
    }
}

/// A mesh on the GPU.
struct GpuMesh {
    vertices: wgpu::Buffer,
    triangles: wgpu::Buffer,
    /// Indices (3 per triangle).
    triangle_count: u32,
    edges: wgpu::Buffer,
    edge_count: u32,
}

/// One draw's uniforms.
struct Slot {
    buffer: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

/// Renders a scene offscreen.
pub struct SceneRenderer {
    opaque: wgpu::RenderPipeline,
    translucent: wgpu::RenderPipeline,
    lines: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    tex_layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    /// 1 × 1 white texture, bound for untextured draws (made on the first sync).
    white: Option<wgpu::BindGroup>,
    /// Per layer with a texture: its bind group.
    textures: HashMap<Layer, wgpu::BindGroup>,
    slots: Vec<Slot>,
    meshes: HashMap<Layer, GpuMesh>,
    corners: HashMap<Layer, Corners>,
    /// Scene whose textures are uploaded.
    textures_of: Option<u64>,
    markers: Option<GpuMesh>,
    /// What was last uploaded; `None`: nothing yet.
    uploaded: Option<UploadKey>,
    color: Option<(wgpu::Texture, wgpu::TextureView, wgpu::Texture, wgpu::TextureView)>,
    size: (u32, u32),
    /// Layers too large for the device's buffers (not drawn).
    pub too_large: Vec<Layer>,
}

/// The fitted mesh's per-vertex colours for the shading: the heatmap when shown and computed
/// (keyed by its geometry version and range), the confidence or provenance when the registration
/// has them (keyed by the quality's identity: its confidences' bits hashed).
fn fitted_colors(scene: &Scene) -> Option<(HeatKey, Vec<[f32; 4]>)> {
    let n = scene.fitted.positions.len();
    let rgba = |c: [f32; 3]| [c[0], c[1], c[2], 1.0];
    match scene.view.shading {
        Shading::Heatmap => {
            let h = scene.heatmap.as_ref().filter(|h| h.distances.len() == n)?;
            let range = scene.heat_range_abs()?;
            Some(((Shading::Heatmap, h.geometry_version, range.to_bits()), crate::heatmap::colors(&h.distances, range)))
        }
        Shading::Confidence | Shading::Provenance => {
            let q = scene.quality.as_ref().filter(|q| q.confidence.len() == n)?;
            let id = q.confidence.iter().fold(0u64, |h, c| h.rotate_left(5) ^ c.to_bits());
            let colors = if scene.view.shading == Shading::Confidence {
                q.confidence.iter().map(|&c| rgba(crate::quality::confidence_color(c))).collect()
            } else {
                q.provenance.iter().map(|&p| rgba(crate::quality::provenance_color(p))).collect()
            };
            Some(((scene.view.shading, id, 0), colors))
        }
        _ => None,
    }
}

/// The wireframe's line list: each edge of `triangles` (over vertices `0..n`) once, as fr-core's
/// mesh adjacency orders them (by lower, then higher vertex).
fn mesh_edges(n: usize, triangles: &[[u32; 3]]) -> Vec<u32> {
    fr_core::topology::Edges::new(n, triangles).iter().flat_map(|e| [e.lo, e.hi]).collect()
}

/// Octahedron marker vertices (flat-shaded: 8 faces × 3 corners) around `c`.
fn push_marker(out: &mut Vec<Vertex>, idx: &mut Vec<u32>, c: Vec3, r: f32, color: [f32; 4]) {
    let axes = [Vec3::X, Vec3::NEG_X, Vec3::Y, Vec3::NEG_Y, Vec3::Z, Vec3::NEG_Z];
    for &sx in &[0usize, 1] {
        for &sy in &[2usize, 3] {
            for &sz in &[4usize, 5] {
                let (a, b, cc) = (axes[sx], axes[sy], axes[sz]);
                // Counter-clockwise from outside.
                let (a, b) = if a.cross(b).dot(cc) > 0.0 { (a, b) } else { (b, a) };
                let n = (a + b + cc).normalize();
                let base = out.len() as u32;
                for p in [a, b, cc] {
                    out.push(Vertex { pos: (c + p * r).to_array(), normal: n.to_array(), color, uv: [0.0; 2] });
                }
                idx.extend([base, base + 1, base + 2]);
            }
        }
    }
}

/// The mesh's buffers, or `None` when one would exceed the device's buffer size limit (a huge
/// scan: the layer is then not drawn rather than failing wgpu validation).
fn upload(device: &wgpu::Device, vertices: &[Vertex], triangles: &[u32], edges: &[u32]) -> Option<GpuMesh> {
    let max = device.limits().max_buffer_size;
    let largest = (std::mem::size_of_val(vertices)).max(std::mem::size_of_val(triangles)).max(std::mem::size_of_val(edges)) as u64;
    if largest > max {
        return None;
    }
    let buf = |label: &str, contents: &[u8], usage| device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage });
    // Empty buffers are not allowed to be bound with a size; keep at least one element.
    let nonempty = |v: &[u32]| if v.is_empty() { vec![0u32; 2] } else { v.to_vec() };
    Some(GpuMesh {
        vertices: buf("vertices", bytemuck::cast_slice(vertices), wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST),
        triangles: buf("triangles", bytemuck::cast_slice(&nonempty(triangles)), wgpu::BufferUsages::INDEX),
        triangle_count: triangles.len() as u32,
        edges: buf("edges", bytemuck::cast_slice(&nonempty(edges)), wgpu::BufferUsages::INDEX),
        edge_count: edges.len() as u32,
    })
}

impl SceneRenderer {
    /// Creates the pipelines (no scene uploaded yet).
    pub fn new(device: &wgpu::Device) -> SceneRenderer {
        let shader =
            device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("fr-viewer mesh shader"), source: wgpu::ShaderSource::Wgsl(SHADER.into()) });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("uniforms"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: false, min_binding_size: None },
                count: None,
            }],
        });
        let tex_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("texture"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("texture"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Linear,
            ..Default::default()
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("mesh"),
            bind_group_layouts: &[Some(&layout), Some(&tex_layout)],
            immediate_size: 0,
        });
        let attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x4, 3 => Float32x2];
        let make = |topology, depth_write: bool, label: &str| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&pl),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some("vs"),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &attrs,
                    })],
                },
                primitive: wgpu::PrimitiveState { topology, cull_mode: None, ..Default::default() },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(depth_write),
                    depth_compare: Some(wgpu::CompareFunction::LessEqual),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some("fs"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: COLOR_FORMAT,
                        blend: Some(wgpu::BlendState::ALPHA_BLENDING),
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        SceneRenderer {
            opaque: make(wgpu::PrimitiveTopology::TriangleList, true, "opaque"),
            translucent: make(wgpu::PrimitiveTopology::TriangleList, false, "translucent"),
            lines: make(wgpu::PrimitiveTopology::LineList, false, "wireframe"),
            layout,
            tex_layout,
            sampler,
            white: None,
            textures: HashMap::new(),
            slots: Vec::new(),
            meshes: HashMap::new(),
            corners: HashMap::new(),
            textures_of: None,
            markers: None,
            uploaded: None,
            color: None,
            size: (0, 0),
            too_large: Vec::new(),
        }
    }

    /// Uploads what changed in the scene since the last call: every mesh when the camera origin
    /// or the scene changed (or on the first call), and the textures with a new scene; only the
    /// fitted mesh's vertices when the geometry version or the heatmap colouring did (a landmark
    /// drag, a refinement swapped in, an animation frame, a new heatmap); the markers when the
    /// landmarks or the selection did.
    pub fn sync(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, scene: &Scene, camera: &Camera) {
        let lms: Vec<[f64; 3]> = scene.target_landmarks.iter().map(|l| l.position).collect();
        let heat = fitted_colors(scene);
        let heat_key = heat.as_ref().map(|(k, _)| *k);
        let key = (scene.geometry_version, lms, scene.selected, camera.origin, heat_key);
        let new_scene = self.textures_of != Some(scene.id);
        if !new_scene && self.uploaded.as_ref() == Some(&key) {
            return;
        }
        if self.white.is_none() {
            let white = image::RgbaImage::from_pixel(1, 1, image::Rgba([255; 4]));
            self.white = Some(texture_bind_group(device, queue, &self.tex_layout, &self.sampler, &white));
        }
        let origin = camera.origin;
        let colors_of = |layer: Layer| if layer == Layer::Fitted { heat.as_ref().map(|(_, c)| c.as_slice()) } else { None };
        if new_scene {
            self.textures.clear();
            for layer in Layer::ALL {
                if let Some(img) = &scene.textures[layer.index()] {
                    let img = fit_texture(img, device.limits().max_texture_dimension_2d);
                    self.textures.insert(layer, texture_bind_group(device, queue, &self.tex_layout, &self.sampler, &img));
                }
            }
            self.textures_of = Some(scene.id);
        }
        let all = new_scene || self.uploaded.as_ref().is_none_or(|u| u.3 != key.3);
        if all {
            self.meshes.clear();
            self.corners.clear();
            self.too_large.clear();
            for layer in Layer::ALL {
                let m = scene.mesh(layer);
                let corners = Corners::of(m);
                let tris: Vec<u32> = corners.triangles.iter().flatten().copied().collect();
                let edges = mesh_edges(corners.vertex.len(), &corners.triangles);
                let verts = corners.vertices(m, scene.display_positions(layer), origin, colors_of(layer));
                match upload(device, &verts, &tris, &edges) {
                    Some(g) => {
                        self.meshes.insert(layer, g);
                    }
                    None => self.too_large.push(layer),
                }
                self.corners.insert(layer, corners);
            }
        } else if self.uploaded.as_ref().is_some_and(|u| u.0 != key.0 || u.4 != key.4)
            && let (Some(gm), Some(c)) = (self.meshes.get(&Layer::Fitted), self.corners.get(&Layer::Fitted))
        {
            // Same topology: rewrite the vertex buffer in place.
            let verts = c.vertices(&scene.fitted, scene.display_positions(Layer::Fitted), origin, colors_of(Layer::Fitted));
            queue.write_buffer(&gm.vertices, 0, bytemuck::cast_slice(&verts));
        }
        let r = (scene.fitted.bounds().diagonal() * 0.006) as f32;
        let (mut v, mut idx) = (Vec::new(), Vec::new());
        for (i, l) in scene.target_landmarks.iter().enumerate() {
            let color = if scene.selected == Some(i) { [1.0, 0.9, 0.1, 1.0] } else { [0.9, 0.15, 0.1, 1.0] };
            push_marker(&mut v, &mut idx, (l.point() - origin).as_vec3(), r, color);
        }
        for p in scene.fitted_landmark_points() {
            push_marker(&mut v, &mut idx, (p - origin).as_vec3(), r * 0.7, [0.15, 0.35, 0.95, 1.0]);
        }
        self.markers = if v.is_empty() { None } else { upload(device, &v, &idx, &[]) };
        self.uploaded = Some(key);
    }

    fn ensure_target(&mut self, device: &wgpu::Device, w: u32, h: u32) {
        if self.color.is_some() && self.size == (w, h) {
            return;
        }
        let tex = |format, usage, label| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let c = tex(
            COLOR_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_SRC,
            "fr-viewer colour",
        );
        let d = tex(DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT, "fr-viewer depth");
        let cv = c.create_view(&Default::default());
        let dv = d.create_view(&Default::default());
        self.color = Some((c, cv, d, dv));
        self.size = (w, h);
    }

    /// The colour texture's view (after a [`SceneRenderer::render`]).
    pub fn color_view(&self) -> Option<&wgpu::TextureView> {
        self.color.as_ref().map(|c| &c.1)
    }

    /// Size of the colour texture.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    fn slot(&mut self, device: &wgpu::Device, i: usize) -> &Slot {
        while self.slots.len() <= i {
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("uniforms"),
                size: std::mem::size_of::<Uniforms>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("uniforms"),
                layout: &self.layout,
                entries: &[wgpu::BindGroupEntry { binding: 0, resource: buffer.as_entire_binding() }],
            });
            self.slots.push(Slot { buffer, bind });
        }
        &self.slots[i]
    }

    /// Renders the scene into the offscreen texture (`w × h` pixels, at least 1 × 1) and submits.
    pub fn render(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, scene: &Scene, camera: &Camera, w: u32, h: u32) {
        let max = device.limits().max_texture_dimension_2d.max(1);
        let (w, h) = (w.clamp(1, max), h.clamp(1, max));
        self.sync(device, queue, scene, camera);
        self.ensure_target(device, w, h);
        let view_proj: Mat4 = camera.view_proj(w as f32 / h as f32);
        let (right, up) = camera.axes();
        let light = (camera.back() + 0.35 * up - 0.25 * right).normalize();
        let diag = 2.0 * camera.radius;
        let eye = camera.eye();
        let uni = |color: [f32; 4], pull: f32, shaded: bool, textured: bool| Uniforms {
            view_proj: view_proj.to_cols_array_2d(),
            color,
            light: light.extend(0.0).to_array(),
            eye: eye.extend(1.0).to_array(),
            params: [pull, if shaded { 1.0 } else { 0.0 }, if textured { 1.0 } else { 0.0 }, 0.0],
        };
        // Base colour of a layer's surface and whether it samples its texture.
        let heat_shown = self.uploaded.as_ref().is_some_and(|u| u.4.is_some());
        let surface = |l: Layer| -> ([f32; 3], bool) {
            match scene.view.shading {
                Shading::Textured if self.textures.contains_key(&l) => ([1.0; 3], true),
                Shading::Heatmap | Shading::Confidence | Shading::Provenance if l == Layer::Fitted && heat_shown => ([1.0; 3], false),
                _ => (l.color(), false),
            }
        };
        // Draw list: (mesh, pipeline, index kind, uniforms).
        enum What {
            Layer(Layer),
            Markers,
        }
        #[derive(Clone, Copy)]
        enum Pipe {
            Opaque,
            Translucent,
            Lines,
        }
        let mut draws: Vec<(What, Pipe, Uniforms)> = Vec::new();
        let visible: Vec<Layer> = Layer::ALL.into_iter().filter(|&l| scene.view.layer(l).visible && scene.view.layer(l).opacity > 0.0).collect();
        for &l in &visible {
            let lv = scene.view.layer(l);
            if lv.opacity >= 1.0 {
                let (c, t) = surface(l);
                draws.push((What::Layer(l), Pipe::Opaque, uni([c[0], c[1], c[2], 1.0], pull_abs(scene, l, diag), true, t)));
            }
        }
        if scene.view.landmarks && self.markers.is_some() {
            // Pulled as the fitted layer is, so the markers on the scan are not hidden by it.
            draws.push((What::Markers, Pipe::Opaque, uni([1.0; 4], pull_abs(scene, Layer::Fitted, diag), true, false)));
        }
        if scene.view.wireframe {
            for &l in &visible {
                let a = scene.view.layer(l).opacity.clamp(0.0, 1.0);
                draws.push((What::Layer(l), Pipe::Lines, uni([0.05, 0.05, 0.06, 0.6 * a], WIRE_PULL * diag + pull_abs(scene, l, diag), false, false)));
            }
        }
        for &l in &visible {
            let lv = scene.view.layer(l);
            if lv.opacity < 1.0 {
                let (c, t) = surface(l);
                draws.push((What::Layer(l), Pipe::Translucent, uni([c[0], c[1], c[2], lv.opacity], pull_abs(scene, l, diag), true, t)));
            }
        }
        for (i, d) in draws.iter().enumerate() {
            let s = self.slot(device, i);
            queue.write_buffer(&s.buffer, 0, bytemuck::bytes_of(&d.2));
        }
        let textured = |what: &What| match what {
            What::Layer(l) if scene.view.shading == Shading::Textured => self.textures.get(l),
            _ => None,
        };
        let (Some((_, cv, _, dv)), Some(white)) = (&self.color, &self.white) else { return };
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("fr-viewer scene") });
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("scene"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: cv,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations { load: wgpu::LoadOp::Clear(BACKGROUND), store: wgpu::StoreOp::Store },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: dv,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            for (i, (what, pipe, _)) in draws.iter().enumerate() {
                let mesh = match what {
                    What::Layer(l) => self.meshes.get(l),
                    What::Markers => self.markers.as_ref(),
                };
                let Some(m) = mesh else { continue };
                let (pipeline, lines) = match pipe {
                    Pipe::Opaque => (&self.opaque, false),
                    Pipe::Translucent => (&self.translucent, false),
                    Pipe::Lines => (&self.lines, true),
                };
                let (buf, count) = if lines { (&m.edges, m.edge_count) } else { (&m.triangles, m.triangle_count) };
                if count == 0 {
                    continue;
                }
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, &self.slots[i].bind, &[]);
                pass.set_bind_group(1, if lines { white } else { textured(what).unwrap_or(white) }, &[]);
                pass.set_vertex_buffer(0, m.vertices.slice(..));
                pass.set_index_buffer(buf.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..count, 0, 0..1);
            }
        }
        queue.submit([enc.finish()]);
    }

    /// Renders and reads the image back (blocking): for tests and screenshots.
    pub fn render_to_image(&mut self, gpu: &Gpu, scene: &Scene, camera: &Camera, w: u32, h: u32) -> Result<image::RgbaImage, String> {
        self.render(&gpu.device, &gpu.queue, scene, camera, w, h);
        let (w, h) = self.size;
        let Some((tex, ..)) = &self.color else { return Err("nothing rendered".into()) };
        let row = (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: row as u64 * h as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo { texture: tex, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
            wgpu::TexelCopyBufferInfo { buffer: &buf, layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(row), rows_per_image: Some(h) } },
            wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        );
        gpu.queue.submit([enc.finish()]);
        let slice = buf.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        gpu.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| format!("GPU poll failed: {e}"))?;
        rx.recv().map_err(|e| format!("readback lost: {e}"))?.map_err(|e| format!("readback failed: {e}"))?;
        let data = slice.get_mapped_range().map_err(|e| format!("cannot map the readback buffer: {e}"))?;
        let mut img = image::RgbaImage::new(w, h);
        for y in 0..h as usize {
            let src = &data[y * row as usize..y * row as usize + w as usize * 4];
            img.as_mut()[y * w as usize * 4..(y + 1) * w as usize * 4].copy_from_slice(src);
        }
        drop(data);
        buf.unmap();
        Ok(img)
    }
}

/// `img`, scaled down (aspect kept) when a side exceeds the device's texture limit.
fn fit_texture(img: &image::RgbaImage, max_side: u32) -> std::borrow::Cow<'_, image::RgbaImage> {
    let (w, h) = img.dimensions();
    if w <= max_side && h <= max_side {
        return std::borrow::Cow::Borrowed(img);
    }
    let s = max_side as f64 / w.max(h) as f64;
    let (nw, nh) = (((w as f64 * s) as u32).max(1), ((h as f64 * s) as u32).max(1));
    std::borrow::Cow::Owned(image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle))
}

/// An sRGB texture of `img` with its mip chain (box-filtered on the CPU), and its bind group.
fn texture_bind_group(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    layout: &wgpu::BindGroupLayout,
    sampler: &wgpu::Sampler,
    img: &image::RgbaImage,
) -> wgpu::BindGroup {
    let (w, h) = img.dimensions();
    let levels = 32 - w.max(h).max(1).leading_zeros();
    let tex = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("layer texture"),
        size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        mip_level_count: levels,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba8UnormSrgb,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    let mut level = std::borrow::Cow::Borrowed(img);
    for mip in 0..levels {
        let (lw, lh) = level.dimensions();
        queue.write_texture(
            wgpu::TexelCopyTextureInfo { texture: &tex, mip_level: mip, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
            level.as_raw(),
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(4 * lw), rows_per_image: Some(lh) },
            wgpu::Extent3d { width: lw, height: lh, depth_or_array_layers: 1 },
        );
        if mip + 1 < levels {
            level = std::borrow::Cow::Owned(image::imageops::resize(level.as_ref(), (lw / 2).max(1), (lh / 2).max(1), image::imageops::FilterType::Triangle));
        }
    }
    let view = tex.create_view(&Default::default());
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("layer texture"),
        layout,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&view) },
            wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(sampler) },
        ],
    })
}
