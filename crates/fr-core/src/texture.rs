//! Texture transfer: carry the scan's appearance onto the fitted source model.
//!
//! Two operations, both built on [`Bvh::line_hit_filtered`] (nearest hit along a line, both
//! directions, within a maximum distance, with a normal-agreement test):
//!
//! - [`transfer_vertex_uvs`] — the founding document's method: from every fitted vertex, cast a
//!   line along its normal into the target, keep the nearest hit, interpolate the hit triangle's
//!   texture coordinates (the *target's* own UV indices) by its barycentric weights. A vertex
//!   without a hit is not face area ([`VertexUvs::face_area`]).
//! - [`synthesize_texture`] — texture map synthesis in the *source's* UV layout: every source UV
//!   triangle is rasterised at the output resolution; for every texel centre, the 3-D point and
//!   the interpolated vertex normal on the fitted surface give a line cast; the hit's target UV
//!   gives a bilinear sample of the target texture. Texels without a hit are uncovered: they take
//!   the source's own texture when one is given ([`TextureParams::fallback_to_source`]), else
//!   the colour of the nearest covered texel. Then *seam-aware padding*: every texel outside the
//!   UV layout within [`TextureParams::padding`] pixels (Euclidean) of it takes the colour of the
//!   nearest layout texel, so each island is extended by its own border colours up to the middle
//!   of the gap to its neighbour, and bilinear filtering and mip-mapping show no black seams.
//!   The result also has a coverage / confidence image and per-texel states.
//!
//! # Conventions
//!
//! UVs are in the OBJ convention (v up): texel `(x, y)` (row 0 at the top of the image) has its
//! centre at `u = (x + ½) / W`, `v = 1 − (y + ½) / H`. A texel belongs to the lowest-indexed
//! source triangle whose UV triangle contains its centre (edges inclusive). Target texture
//! samples are bilinear with clamp-to-edge; with [`TextureParams::island_aware_sampling`] taps
//! whose centres lie outside every target UV triangle (the atlas background, often black) are
//! left out of the average, so colours do not bleed in from outside the target's islands.
//!
//! Lengths are relative to the target's bounding-box diagonal unless their name ends in `_abs`.
//!
//! # Determinism
//!
//! Every texel is computed from the inputs alone (its owner triangle, its cast, its samples), and
//! the fill uses an exact Euclidean nearest-texel transform with fixed tie-breaking, so the
//! output bytes do not depend on the number of threads.
//!
//! No file I/O here: [`crate::io`] loads textures ([`crate::io::load_texture`]) and writes PNGs.

// `!(x > 0.0)` is deliberate: also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::time::Instant;

use glam::{DVec2, DVec3};
use image::Rgba;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::bvh::{Bvh, ClosestPoint, RayHit};
use crate::mesh::UvChannel;

use crate::{Error, Mesh, Result};
/// The RGBA8 image type of textures (the `image` crate's), re-exported for callers.
pub use image::RgbaImage;

/// Largest output texture side accepted by [`synthesize_texture`], in pixels.
pub const MAX_TEXTURE_SIZE: u32 = 16384;

/// Rows of texels processed as one parallel work item.
const BAND: usize = 16;

/// How lines are cast from the fitted surface into the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CastParams {
    /// Longest distance searched along the normal, in each direction, relative to the target's
    /// bounding-box diagonal. Default 0.02 (as the registration's face-area gate).
    pub max_distance: f64,
    /// Absolute override of [`CastParams::max_distance`], in target units. Default `None`.
    pub max_distance_abs: Option<f64>,
    /// Normal-agreement test: largest angle (radians) between the fitted surface's normal and
    /// the normal of a hit target triangle; hits beyond it are ignored (the cast goes on to the
    /// next nearest). This keeps the back side of thin parts (lips, eyelids, ears) out. Needs the
    /// target's triangles wound as the source's (outward); `None` disables the test.
    /// Default 60° (as the registration's ICP).
    pub max_normal_angle: Option<f64>,
    /// Closest-point fallback: where the line finds no accepted hit, use the closest point of the
    /// target if it lies within this distance, relative to the target's diagonal (no normal
    /// test). This catches what a line along the normal misses: surfaces the scan only has
    /// roughly (inner lips and eyelid rims that a single-view scan flattens, curled parts) and
    /// points just beyond a jagged scan border. `None` is the document's method exactly (line
    /// casts only). Default 0.01.
    pub closest_fallback: Option<f64>,
}

impl Default for CastParams {
    fn default() -> Self {
        CastParams { max_distance: 0.02, max_distance_abs: None, max_normal_angle: Some(60f64.to_radians()), closest_fallback: Some(0.01) }
    }
}

impl CastParams {
    /// The absolute maximum distance for a target of bounding-box diagonal `diagonal`.
    pub fn max_distance_for(&self, diagonal: f64) -> f64 {
        self.max_distance_abs.unwrap_or(self.max_distance * diagonal)
    }

    fn validate(&self) -> Result<()> {
        let d = self.max_distance_abs.unwrap_or(self.max_distance);
        if !(d > 0.0) || !d.is_finite() {
            return Err(Error::input("texture parameters", format!("max_distance must be positive and finite, got {d}")));
        }
        if let Some(c) = self.closest_fallback
            && (!(c >= 0.0) || !c.is_finite())
        {
            return Err(Error::input("texture parameters", format!("closest_fallback must be ≥ 0 and finite, got {c}")));
        }
        if let Some(a) = self.max_normal_angle
            && (!(a >= 0.0) || !a.is_finite())
        {
            return Err(Error::input("texture parameters", format!("max_normal_angle must be ≥ 0 radians, got {a}")));
        }
        Ok(())
    }
}

/// Parameters of [`synthesize_texture`], with documented defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TextureParams {
    /// Output width in pixels. Default 2048.
    pub width: u32,
    /// Output height in pixels. Default 2048.
    pub height: u32,
    /// Padding: texels outside the source's UV layout within this many pixels (Euclidean) of it
    /// take the colour of the nearest layout texel. Default 16.
    pub padding: u32,
    /// Line casts.
    pub cast: CastParams,
    /// Uncovered texels (no hit) take the source's own texture when one is passed to
    /// [`synthesize_texture`]. Default true. Otherwise (or without a source texture) they take
    /// the colour of the nearest covered texel.
    pub fallback_to_source: bool,
    /// Leave target texture taps outside the target's UV islands out of bilinear samples.
    /// Default true.
    pub island_aware_sampling: bool,
}

impl Default for TextureParams {
    fn default() -> Self {
        TextureParams { width: 2048, height: 2048, padding: 16, cast: CastParams::default(), fallback_to_source: true, island_aware_sampling: true }
    }
}

/// Where a query (a fitted vertex's or a texel's line along its normal) met the target: a
/// point on a target triangle, found along the line or, failing that, as the closest point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetHit {
    /// The point on the target.
    pub point: DVec3,
    /// Index of the target triangle.
    pub triangle: u32,
    /// Barycentric coordinates `(w0, w1, w2)` of `point` w.r.t. the triangle's corners.
    pub barycentric: DVec3,
    /// How it was found.
    pub found: Found,
}

/// How a [`TargetHit`] was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Found {
    /// Along the line: `t` is the signed line parameter, target units along the unit normal.
    Line {
        /// The line parameter of the hit.
        t: f64,
    },
    /// The closest target point (the fallback, [`CastParams::closest_fallback`]).
    Closest {
        /// Distance from the query point, target units.
        distance: f64,
    },
}

impl TargetHit {
    fn line(h: RayHit) -> TargetHit {
        TargetHit { point: h.point, triangle: h.triangle, barycentric: h.barycentric, found: Found::Line { t: h.t } }
    }

    fn closest(cp: ClosestPoint) -> TargetHit {
        TargetHit { point: cp.point, triangle: cp.triangle, barycentric: cp.barycentric, found: Found::Closest { distance: cp.distance } }
    }

    /// True for a closest-point fallback.
    pub fn is_closest(&self) -> bool {
        matches!(self.found, Found::Closest { .. })
    }
}

/// The target side of a transfer: the scan, its BVH, its face normals and UVs.
pub struct TextureTarget<'a> {
    mesh: &'a Mesh,
    uv: &'a UvChannel,
    bvh: std::borrow::Cow<'a, Bvh>,
    face_normals: Vec<DVec3>,
    diagonal: f64,
}

impl<'a> TextureTarget<'a> {
    /// Prepares `mesh` (named `what` in errors) as a transfer target: builds its BVH.
    /// Fails when the mesh has no texture coordinates or is invalid ([`TextureTarget::check`]).
    pub fn new(mesh: &'a Mesh, what: &str) -> Result<TextureTarget<'a>> {
        let uv = Self::check(mesh, what)?;
        Ok(Self::build(mesh, uv, std::borrow::Cow::Owned(Bvh::from_mesh(mesh))))
    }

    /// [`TextureTarget::new`] with the BVH already built over `mesh` (e.g. the registration's,
    /// when cleaning left the scan as it was): `bvh` must index exactly `mesh`'s triangles.
    pub fn with_bvh(mesh: &'a Mesh, what: &str, bvh: &'a Bvh) -> Result<TextureTarget<'a>> {
        let uv = Self::check(mesh, what)?;
        Ok(Self::build(mesh, uv, std::borrow::Cow::Borrowed(bvh)))
    }

    /// Checks that `mesh` (named `what`) can be a transfer target, without building anything:
    /// it is valid and has a non-empty texture-coordinate channel (returned).
    pub fn check(mesh: &'a Mesh, what: &str) -> Result<&'a UvChannel> {
        mesh.validate(what)?;
        let Some(uv) = mesh.uv.as_ref() else {
            return Err(Error::mesh(
                what,
                "the target has no texture coordinates (OBJ `vt` / glTF TEXCOORD_0 / PLY u v), so its texture cannot be transferred",
            ));
        };
        if uv.coords.is_empty() {
            return Err(Error::mesh(what, "the target has an empty texture-coordinate channel"));
        }
        Ok(uv)
    }

    fn build(mesh: &'a Mesh, uv: &'a UvChannel, bvh: std::borrow::Cow<'a, Bvh>) -> TextureTarget<'a> {
        TextureTarget { mesh, uv, bvh, face_normals: mesh.face_normals(), diagonal: mesh.bounds().diagonal() }
    }

    /// The target mesh.
    pub fn mesh(&self) -> &Mesh {
        self.mesh
    }

    /// Its BVH.
    pub fn bvh(&self) -> &Bvh {
        &self.bvh
    }

    /// Its bounding-box diagonal.
    pub fn diagonal(&self) -> f64 {
        self.diagonal
    }

    /// Per line `origins[k] + t·normals[k]` (`normals[k]` unit, not zero): the nearest accepted
    /// hit with `|t| ≤ max_t`; else, with `closest_abs`, the closest target point within that
    /// distance. On the calling thread, in order (coherent queries, e.g. one band of texels; the
    /// line casts are interleaved).
    fn cast_many(&self, origins: &[DVec3], normals: &[DVec3], c: &Cast) -> Vec<Option<TargetHit>> {
        let lines = match c.cos_min {
            None => self.bvh.line_hits_filtered_here(origins, normals, c.max_t, |_, _, _| true),
            Some(cm) => self.bvh.line_hits_filtered_here(origins, normals, c.max_t, |f, _, n| self.face_normals[f as usize].dot(n) >= cm),
        };
        lines
            .into_iter()
            .zip(origins)
            .map(|(line, &o)| match line {
                Some(h) => Some(TargetHit::line(h)),
                None => self.closest_fallback(o, c),
            })
            .collect()
    }

    /// The closest target point within `c.closest_abs` (when set).
    fn closest_fallback(&self, origin: DVec3, c: &Cast) -> Option<TargetHit> {
        Some(TargetHit::closest(self.bvh.closest_point(origin, c.closest_abs?)?))
    }

    /// Target texture coordinate of a hit (the target's own UV indices).
    #[inline]
    pub fn hit_uv(&self, hit: &TargetHit) -> DVec2 {
        let [a, b, c] = self.uv.triangles[hit.triangle as usize];
        let w = hit.barycentric;
        w.x * self.uv.coords[a as usize] + w.y * self.uv.coords[b as usize] + w.z * self.uv.coords[c as usize]
    }

    /// Cosine of the angle between the query normal and the hit triangle's normal.
    #[inline]
    fn agreement(&self, hit: &TargetHit, normal: DVec3) -> f64 {
        self.face_normals[hit.triangle as usize].dot(normal)
    }
}

/// Cast parameters in absolute units.
struct Cast {
    max_t: f64,
    cos_min: Option<f64>,
    closest_abs: Option<f64>,
}

impl Cast {
    fn new(p: &CastParams, diagonal: f64) -> Cast {
        Cast { max_t: p.max_distance_for(diagonal), cos_min: p.max_normal_angle.map(f64::cos), closest_abs: p.closest_fallback.map(|c| c * diagonal) }
    }
}

/// Result of [`transfer_vertex_uvs`].
#[derive(Debug, Clone)]
pub struct VertexUvs {
    /// Target texture coordinate per fitted vertex (OBJ convention); zero where there is no hit.
    pub uv: Vec<DVec2>,
    /// Face-area mask: true where the cast hit the target.
    pub face_area: Vec<bool>,
    /// The hit per vertex (along its line, or the closest-point fallback).
    pub hits: Vec<Option<TargetHit>>,
    /// True where the hit is a closest-point fallback ([`CastParams::closest_fallback`]).
    pub closest: Vec<bool>,
    /// Fraction of vertices with a hit (line or fallback).
    pub hit_rate: f64,
    /// Fraction of vertices with a line hit.
    pub line_hit_rate: f64,
    /// Wall time, seconds.
    pub seconds: f64,
}

impl VertexUvs {
    /// The fitted mesh textured the document's way: per-vertex target UVs (one UV per position
    /// vertex, so `uv.triangles == triangles`), referring to the target's texture image.
    /// Vertices outside the face area get UV (0, 0).
    pub fn apply(&self, fitted: &Mesh, target: &Mesh) -> Mesh {
        let mut m = fitted.clone();
        m.uv = Some(UvChannel { coords: self.uv.clone(), triangles: fitted.triangles.clone() });
        m.texture = target.texture.clone();
        m
    }
}

/// Per-vertex UV transfer (the document's method): a line along each fitted vertex normal, both
/// ways, nearest accepted hit, barycentric interpolation of the target's texture coordinates.
pub fn transfer_vertex_uvs(fitted: &Mesh, target: &TextureTarget, params: &CastParams) -> Result<VertexUvs> {
    let t0 = Instant::now();
    params.validate()?;
    fitted.validate("fitted model")?;
    let normals = fitted.vertex_normals();
    let c = Cast::new(params, target.diagonal);
    let lines = target.bvh.line_hits_filtered(&fitted.positions, &normals, c.max_t, |q, f, _| match c.cos_min {
        None => true,
        Some(cm) => target.face_normals[f as usize].dot(normals[q]) >= cm,
    });
    // A zero normal (isolated vertex) gives no line hit: `line_hits` refuses a zero direction.
    let n_line = lines.iter().filter(|h| h.is_some()).count();
    let misses: Vec<usize> = (0..lines.len()).filter(|&i| lines[i].is_none()).collect();
    let mut closest = vec![false; lines.len()];
    let mut hits: Vec<Option<TargetHit>> = lines.into_iter().map(|h| h.map(TargetHit::line)).collect();
    if let Some(cd) = c.closest_abs {
        let pts: Vec<DVec3> = misses.iter().map(|&i| fitted.positions[i]).collect();
        for (&i, cp) in misses.iter().zip(target.bvh.closest_points(&pts, cd)) {
            if let Some(cp) = cp {
                hits[i] = Some(TargetHit::closest(cp));
                closest[i] = true;
            }
        }
    }
    let uv: Vec<DVec2> = hits.iter().map(|h| h.as_ref().map_or(DVec2::ZERO, |h| target.hit_uv(h))).collect();
    let face_area: Vec<bool> = hits.iter().map(Option::is_some).collect();
    let n_hit = face_area.iter().filter(|&&b| b).count();
    let n = fitted.positions.len().max(1) as f64;
    Ok(VertexUvs { uv, face_area, hits, closest, hit_rate: n_hit as f64 / n, line_hit_rate: n_line as f64 / n, seconds: t0.elapsed().as_secs_f64() })
}

/// What became of a texel of a synthesized texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[repr(u8)]
pub enum TexelState {
    /// Outside the source's UV layout and beyond the padding: transparent black.
    Empty = 0,
    /// In the layout, colour sampled from the target (the scan covers it).
    Covered = 1,
    /// In the layout, no hit; colour from the source's own texture.
    Fallback = 2,
    /// In the layout, no hit; colour of the nearest covered (or fallback) texel.
    Filled = 3,
    /// Outside the layout, within the padding: colour of the nearest layout texel.
    Padding = 4,
}

/// Counts and timings of a synthesis (serialisable into reports).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TextureReport {
    /// Output width, pixels.
    pub width: u32,
    /// Output height, pixels.
    pub height: u32,
    /// Padding used, pixels.
    pub padding: u32,
    /// Maximum cast distance used, target units.
    pub max_distance_abs: f64,
    /// Texels inside the source's UV layout (cast).
    pub layout_texels: u64,
    /// Layout texels with a hit (colour from the scan).
    pub covered_texels: u64,
    /// Covered texels whose sample comes from the closest-point fallback (included in
    /// `covered_texels`).
    pub closest_texels: u64,
    /// Layout texels coloured from the source's texture.
    pub fallback_texels: u64,
    /// Layout texels coloured from the nearest covered texel.
    pub filled_texels: u64,
    /// Texels outside the layout coloured by padding.
    pub padded_texels: u64,
    /// `covered_texels / layout_texels`: the texel hit rate.
    pub texel_hit_rate: f64,
    /// Rasterisation, casts and target texture samples, seconds.
    pub cast_seconds: f64,
    /// Fill of uncovered texels and padding, seconds.
    pub fill_seconds: f64,
    /// Whole synthesis, seconds.
    pub total_seconds: f64,
}

/// Result of [`synthesize_texture`].
#[derive(Debug, Clone)]
pub struct SynthesizedTexture {
    /// The texture in the source's UV layout, RGBA8: opaque wherever a colour was written
    /// (covered, fallback, filled, padding), transparent black elsewhere.
    pub image: RgbaImage,
    /// Coverage / confidence, grey RGBA8 (opaque): 0 where the scan does not cover the texel,
    /// else `1 + 254·c` with `c` = normal agreement (cosine) × (1 − |t| / max distance) for a
    /// line hit, `½ (1 − distance / fallback distance)` for a closest-point fallback.
    pub coverage: RgbaImage,
    /// State of every texel, row-major from the top row (`y · width + x`).
    pub states: Vec<TexelState>,
    /// Source triangle owning each texel (`u32::MAX` outside the layout), row-major.
    pub owner: Vec<u32>,
    /// Counts and timings.
    pub report: TextureReport,
}

/// Colours of a mesh's texture at surface points: a bilinear sampler of `image` whose taps
/// outside the mesh's UV islands are left out (as the texture synthesis samples).
pub struct SurfaceColour<'a> {
    mesh: &'a Mesh,
    uv: &'a UvChannel,
    sampler: Sampler<'a>,
}

impl<'a> SurfaceColour<'a> {
    /// The sampler of `mesh`'s texture `image`; `None` when the mesh has no UVs.
    pub fn new(mesh: &'a Mesh, image: &'a RgbaImage) -> Option<SurfaceColour<'a>> {
        let uv = mesh.uv.as_ref().filter(|u| !u.coords.is_empty() && u.triangles.len() == mesh.triangles.len())?;
        Some(SurfaceColour { mesh, uv, sampler: Sampler::new(image, Some(uv)) })
    }

    /// RGB (0–255) at the point with barycentric coordinates `w` on triangle `triangle`.
    pub fn at(&self, triangle: u32, w: DVec3) -> [f64; 3] {
        let [a, b, c] = self.uv.triangles[triangle as usize];
        let uv = w.x * self.uv.coords[a as usize] + w.y * self.uv.coords[b as usize] + w.z * self.uv.coords[c as usize];
        let s = self.sampler.sample(uv);
        [s[0], s[1], s[2]]
    }

    /// The mesh sampled.
    pub fn mesh(&self) -> &Mesh {
        self.mesh
    }
}

/// Bilinear sampler of a texture with an optional mask of usable texels.
struct Sampler<'a> {
    image: &'a RgbaImage,
    mask: Option<Vec<bool>>,
}

impl<'a> Sampler<'a> {
    fn new(image: &'a RgbaImage, uv: Option<&UvChannel>) -> Sampler<'a> {
        let mask = uv.map(|uv| uv_coverage_mask(uv, image.width() as usize, image.height() as usize));
        Sampler { image, mask }
    }

    /// Bilinear sample at `uv` (OBJ convention), clamp to edge; taps outside the mask are left
    /// out (all four outside: plain bilinear).
    fn sample(&self, uv: DVec2) -> [f64; 4] {
        let (w, h) = (self.image.width() as i64, self.image.height() as i64);
        let x = uv.x * w as f64 - 0.5;
        let y = (1.0 - uv.y) * h as f64 - 0.5;
        if !x.is_finite() || !y.is_finite() {
            return [0.0; 4];
        }
        let (xf, yf) = (x.floor(), y.floor());
        let (fx, fy) = (x - xf, y - yf);
        let (x0, y0) = (xf as i64, yf as i64);
        let taps = [(x0, y0, (1.0 - fx) * (1.0 - fy)), (x0 + 1, y0, fx * (1.0 - fy)), (x0, y0 + 1, (1.0 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)];
        let raw = self.image.as_raw();
        let mut acc = [0.0f64; 4];
        let mut wsum = 0.0;
        let add = |acc: &mut [f64; 4], wsum: &mut f64, use_mask: bool| {
            for &(tx, ty, wt) in &taps {
                let (cx, cy) = (tx.clamp(0, w - 1) as usize, ty.clamp(0, h - 1) as usize);
                let i = cy * w as usize + cx;
                if use_mask && self.mask.as_ref().is_some_and(|m| !m[i]) {
                    continue;
                }
                let p = &raw[4 * i..4 * i + 4];
                for k in 0..4 {
                    acc[k] += wt * p[k] as f64;
                }
                *wsum += wt;
            }
        };
        add(&mut acc, &mut wsum, true);
        if !(wsum > 1e-9) {
            acc = [0.0; 4];
            wsum = 0.0;
            add(&mut acc, &mut wsum, false);
        }
        if !(wsum > 0.0) {
            return [0.0; 4];
        }
        acc.map(|a| a / wsum)
    }
}

/// Texels of a `w × h` image whose centre lies in some UV triangle (edges inclusive).
fn uv_coverage_mask(uv: &UvChannel, w: usize, h: usize) -> Vec<bool> {
    let mut mask = vec![false; w * h];
    for t in &uv.triangles {
        let p = t.map(|i| uv_to_pixel(uv.coords[i as usize], w, h));
        for_each_texel(p, w, 0, h, |x, y, _| mask[y * w + x] = true);
    }
    mask
}

/// UV (OBJ convention) to continuous pixel coordinates (texel centres at half-integers).
#[inline]
fn uv_to_pixel(uv: DVec2, w: usize, h: usize) -> DVec2 {
    DVec2::new(uv.x * w as f64, (1.0 - uv.y) * h as f64)
}

/// Calls `f(x, y, barycentric)` for every texel with `y ∈ [y_lo, y_hi)` whose centre lies in the
/// pixel-space triangle `p` (edges inclusive). Degenerate triangles cover nothing.
#[inline]
fn for_each_texel(p: [DVec2; 3], w: usize, y_lo: usize, y_hi: usize, mut f: impl FnMut(usize, usize, DVec3)) {
    let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
    if !(area.abs() > 1e-12) || !area.is_finite() {
        return;
    }
    let lo = p[0].min(p[1]).min(p[2]);
    let hi = p[0].max(p[1]).max(p[2]);
    // Texel centres x + 0.5 ∈ [lo, hi].
    let x0 = (lo.x - 0.5).ceil().max(0.0);
    let x1 = (hi.x - 0.5).floor().min(w as f64 - 1.0);
    let y0 = (lo.y - 0.5).ceil().max(y_lo as f64);
    let y1 = (hi.y - 0.5).floor().min(y_hi as f64 - 1.0);
    if !(x0 <= x1) || !(y0 <= y1) {
        return;
    }
    let inv = 1.0 / area;
    const EPS: f64 = -1e-9;
    for y in y0 as usize..=y1 as usize {
        let cy = y as f64 + 0.5;
        for x in x0 as usize..=x1 as usize {
            let c = DVec2::new(x as f64 + 0.5, cy);
            let w0 = (p[1] - c).perp_dot(p[2] - c) * inv;
            let w1 = (p[2] - c).perp_dot(p[0] - c) * inv;
            let w2 = 1.0 - w0 - w1;
            if w0 >= EPS && w1 >= EPS && w2 >= EPS {
                f(x, y, DVec3::new(w0, w1, w2));
            }
        }
    }
}

/// Texture map synthesis in the source's UV layout (see the module docs).
///
/// `fitted` is the fitted source model (its positions on the target, the source's UVs);
/// `target_texture` the scan's texture image, indexed by the target's UVs; `source_texture` the
/// source's own texture (same UV layout as `fitted`, any resolution), used for uncovered texels
/// when [`TextureParams::fallback_to_source`] is set.
pub fn synthesize_texture(
    fitted: &Mesh,
    target: &TextureTarget,
    target_texture: &RgbaImage,
    source_texture: Option<&RgbaImage>,
    params: &TextureParams,
) -> Result<SynthesizedTexture> {
    let t0 = Instant::now();
    let suv = check_synthesis_inputs(fitted, target_texture, params)?;
    let (w, h) = (params.width as usize, params.height as usize);
    let pass = CastPass {
        fitted,
        normals: fitted.vertex_normals(),
        target,
        cast: Cast::new(&params.cast, target.diagonal),
        sampler: Sampler::new(target_texture, params.island_aware_sampling.then_some(target.uv)),
        fallback: source_texture.filter(|t| params.fallback_to_source && t.width() > 0 && t.height() > 0).map(|t| Sampler::new(t, None)),
        pix: suv.triangles.iter().map(|t| t.map(|i| uv_to_pixel(suv.coords[i as usize], w, h))).collect(),
        w,
        h,
    };
    let bands = pass.bands();
    let mut raster = Raster::join(bands.par_iter().enumerate().map(|(b, tris)| pass.band(b, tris)).collect(), w * h);
    let cast_seconds = t0.elapsed().as_secs_f64();

    let t_fill = Instant::now();
    let filled = raster.fill_uncovered(w, h);
    let padded = raster.pad(params.padding, w, h);
    let fill_seconds = t_fill.elapsed().as_secs_f64();

    let count = |st: TexelState| raster.states.iter().filter(|&&s| s == st).count() as u64;
    let (covered, fallback_n) = (count(TexelState::Covered), count(TexelState::Fallback));
    let layout_texels = covered + fallback_n + filled;
    let report = TextureReport {
        width: params.width,
        height: params.height,
        padding: params.padding,
        max_distance_abs: pass.cast.max_t,
        layout_texels,
        covered_texels: covered,
        closest_texels: raster.closest,
        fallback_texels: fallback_n,
        filled_texels: filled,
        padded_texels: padded,
        texel_hit_rate: covered as f64 / layout_texels.max(1) as f64,
        cast_seconds,
        fill_seconds,
        total_seconds: t0.elapsed().as_secs_f64(),
    };
    raster.finish(w, h, report)
}

/// Checks the inputs of [`synthesize_texture`]; returns the fitted model's UV channel.
fn check_synthesis_inputs<'a>(fitted: &'a Mesh, target_texture: &RgbaImage, params: &TextureParams) -> Result<&'a UvChannel> {
    params.cast.validate()?;
    fitted.validate("fitted model")?;
    let Some(suv) = fitted.uv.as_ref() else {
        return Err(Error::mesh("fitted model", "has no texture coordinates: the texture is synthesized in its UV layout"));
    };
    for (name, s) in [("width", params.width), ("height", params.height)] {
        if s == 0 || s > MAX_TEXTURE_SIZE {
            return Err(Error::input("texture parameters", format!("{name} must be 1..={MAX_TEXTURE_SIZE} pixels, got {s}")));
        }
    }
    if target_texture.width() == 0 || target_texture.height() == 0 {
        return Err(Error::input("target texture", "the image is empty (0 pixels)"));
    }
    Ok(suv)
}

/// What the cast pass of [`synthesize_texture`] reads: the fitted surface, the target, the
/// samplers and the source UV triangles in pixel space (`w × h`).
struct CastPass<'a> {
    fitted: &'a Mesh,
    normals: Vec<DVec3>,
    target: &'a TextureTarget<'a>,
    cast: Cast,
    sampler: Sampler<'a>,
    fallback: Option<Sampler<'a>>,
    pix: Vec<[DVec2; 3]>,
    w: usize,
    h: usize,
}

/// One texel to colour: its index in the band, its pixel, the fitted surface normal there and
/// its line's slot in the band's casts (`None`: no normal, no cast).
type Texel = (usize, usize, usize, DVec3, Option<usize>);

/// One band's share of the [`Raster`] (see there), and its closest-point fallback count.
struct BandOut {
    rgba: Vec<u8>,
    state: Vec<TexelState>,
    conf: Vec<u8>,
    owner: Vec<u32>,
    closest: u64,
}

impl CastPass<'_> {
    /// The source UV triangles of each band of [`BAND`] rows, in triangle order.
    fn bands(&self) -> Vec<Vec<u32>> {
        let mut bands: Vec<Vec<u32>> = vec![Vec::new(); self.h.div_ceil(BAND)];
        for (f, p) in self.pix.iter().enumerate() {
            let lo = p[0].y.min(p[1].y).min(p[2].y);
            let hi = p[0].y.max(p[1].y).max(p[2].y);
            if !(lo.is_finite() && hi.is_finite()) {
                continue;
            }
            let y0 = (lo - 0.5).ceil().max(0.0);
            let y1 = (hi - 0.5).floor().min(self.h as f64 - 1.0);
            if !(y0 <= y1) {
                continue;
            }
            for band in &mut bands[y0 as usize / BAND..=y1 as usize / BAND] {
                band.push(f as u32);
            }
        }
        bands
    }

    /// Band `b` (triangles `tris`): rasterised, its lines cast together (interleaved), sampled.
    fn band(&self, b: usize, tris: &[u32]) -> BandOut {
        let y_lo = b * BAND;
        let y_hi = (y_lo + BAND).min(self.h);
        let n = (y_hi - y_lo) * self.w;
        let mut o = BandOut { rgba: vec![0; 4 * n], state: vec![TexelState::Empty; n], conf: vec![0; n], owner: vec![u32::MAX; n], closest: 0 };
        let (texels, ps, ns) = self.rasterise(tris, y_lo, y_hi, &mut o.owner);
        let hits = self.target.cast_many(&ps, &ns, &self.cast);
        for (i, x, y, nrm, cast_slot) in texels {
            let hit = cast_slot.and_then(|k| hits.get(k).copied().flatten());
            if let Some(c) = self.colour(hit.as_ref(), nrm, x, y, i, &mut o) {
                let px = &mut o.rgba[4 * i..4 * i + 4];
                for k in 0..3 {
                    px[k] = c[k].round().clamp(0.0, 255.0) as u8;
                }
                px[3] = 255;
            }
        }
        o
    }

    /// Each texel's surface point and normal in rows `y_lo..y_hi` (first owner wins, written to
    /// `owner`); texels with a normal get a line, numbered in the returned points and normals.
    fn rasterise(&self, tris: &[u32], y_lo: usize, y_hi: usize, owner: &mut [u32]) -> (Vec<Texel>, Vec<DVec3>, Vec<DVec3>) {
        let (fitted, normals, w) = (self.fitted, &self.normals, self.w);
        let mut texels: Vec<Texel> = Vec::new();
        let (mut ps, mut ns) = (Vec::new(), Vec::new());
        for &f in tris {
            let [ia, ib, ic] = fitted.triangles[f as usize].map(|i| i as usize);
            let (pa, pb, pc) = (fitted.positions[ia], fitted.positions[ib], fitted.positions[ic]);
            let (na, nb, nc) = (normals[ia], normals[ib], normals[ic]);
            for_each_texel(self.pix[f as usize], w, y_lo, y_hi, |x, y, bw| {
                let i = (y - y_lo) * w + x;
                if owner[i] != u32::MAX {
                    return;
                }
                owner[i] = f;
                let nrm = (bw.x * na + bw.y * nb + bw.z * nc).normalize_or_zero();
                let cast_slot = (nrm != DVec3::ZERO).then(|| {
                    ps.push(bw.x * pa + bw.y * pb + bw.z * pc);
                    ns.push(nrm);
                    ps.len() - 1
                });
                texels.push((i, x, y, nrm, cast_slot));
            });
        }
        (texels, ps, ns)
    }

    /// Texel `i` (pixel `x, y`, normal `nrm`) of a band: its state and confidence in `o`, and
    /// its colour (the scan's at the hit; else the source's own texture; else none yet).
    fn colour(&self, hit: Option<&TargetHit>, nrm: DVec3, x: usize, y: usize, i: usize, o: &mut BandOut) -> Option<[f64; 4]> {
        let Some(hit) = hit else {
            let Some(s) = &self.fallback else {
                o.state[i] = TexelState::Filled;
                return None;
            };
            o.state[i] = TexelState::Fallback;
            return Some(s.sample(DVec2::new((x as f64 + 0.5) / self.w as f64, 1.0 - (y as f64 + 0.5) / self.h as f64)));
        };
        let c = match hit.found {
            // Fallback: half confidence at most, falling with the distance.
            Found::Closest { distance } => 0.5 * (1.0 - distance / self.cast.closest_abs.unwrap_or(f64::INFINITY)).clamp(0.0, 1.0),
            Found::Line { t } => self.target.agreement(hit, nrm).clamp(0.0, 1.0) * (1.0 - t.abs() / self.cast.max_t).clamp(0.0, 1.0),
        };
        o.conf[i] = 1 + (254.0 * c.clamp(0.0, 1.0)).round() as u8;
        if hit.is_closest() {
            o.closest += 1;
        }
        o.state[i] = TexelState::Covered;
        Some(self.sampler.sample(self.target.hit_uv(hit)))
    }
}

/// The synthesized texture while it is made: RGBA8, texel states, confidence and owning source
/// triangle per texel (row-major from the top row), and the closest-point fallback count.
struct Raster {
    rgba: Vec<u8>,
    states: Vec<TexelState>,
    conf: Vec<u8>,
    owner: Vec<u32>,
    closest: u64,
}

impl Raster {
    /// The bands, top to bottom, as one raster of `texels` texels.
    fn join(outs: Vec<BandOut>, texels: usize) -> Raster {
        let mut r = Raster {
            rgba: Vec::with_capacity(4 * texels),
            states: Vec::with_capacity(texels),
            conf: Vec::with_capacity(texels),
            owner: Vec::with_capacity(texels),
            closest: 0,
        };
        for o in outs {
            r.closest += o.closest;
            r.rgba.extend_from_slice(&o.rgba);
            r.states.extend_from_slice(&o.state);
            r.conf.extend_from_slice(&o.conf);
            r.owner.extend_from_slice(&o.owner);
        }
        r
    }

    /// Fill: layout texels without a colour ([`TexelState::Filled`]) take the nearest coloured
    /// texel's (neutral grey when nothing is coloured). Returns how many there are.
    fn fill_uncovered(&mut self, w: usize, h: usize) -> u64 {
        let filled = self.states.iter().filter(|&&s| s == TexelState::Filled).count() as u64;
        if filled == 0 {
            return 0;
        }
        let coloured: Vec<bool> = self.states.iter().map(|s| matches!(s, TexelState::Covered | TexelState::Fallback)).collect();
        if coloured.iter().any(|&c| c) {
            self.copy_from_nearest(&coloured, w, h, |s, _| (s == TexelState::Filled).then_some(TexelState::Filled));
        } else {
            // Nothing covered at all: neutral grey.
            self.rgba.par_chunks_mut(4).zip(self.states.par_iter()).for_each(|(px, s)| {
                if *s == TexelState::Filled {
                    px.copy_from_slice(&[128, 128, 128, 255]);
                }
            });
        }
        filled
    }

    /// Padding: texels outside the layout within `padding` pixels of it take the nearest layout
    /// texel's colour ([`TexelState::Padding`]). Returns how many.
    fn pad(&mut self, padding: u32, w: usize, h: usize) -> u64 {
        if padding == 0 {
            return 0;
        }
        let layout: Vec<bool> = self.states.iter().map(|&s| s != TexelState::Empty).collect();
        if !layout.iter().any(|&c| c) {
            return 0;
        }
        let lim = padding as u64 * padding as u64;
        self.copy_from_nearest(&layout, w, h, |s, d2| (s == TexelState::Empty && d2 <= lim).then_some(TexelState::Padding))
    }

    /// The step shared by the fill and the padding: every texel for which `take(state, squared
    /// distance to its nearest seed)` gives a new state gets that state and the colour of its
    /// nearest seed texel (as it was before this pass). Returns how many.
    fn copy_from_nearest(&mut self, seeds: &[bool], w: usize, h: usize, take: impl Fn(TexelState, u64) -> Option<TexelState> + Sync) -> u64 {
        let near = nearest_seed(seeds, w, h);
        let src = self.rgba.clone();
        self.rgba
            .par_chunks_mut(4)
            .zip(self.states.par_iter_mut())
            .zip(near.par_iter())
            .map(|((px, s), &(j, d2))| match take(*s, d2) {
                Some(new) if j != u32::MAX => {
                    px.copy_from_slice(&src[4 * j as usize..4 * j as usize + 4]);
                    *s = new;
                    1u64
                }
                _ => 0,
            })
            .sum()
    }

    /// The finished texture, its coverage image and `report`.
    fn finish(self, w: usize, h: usize, report: TextureReport) -> Result<SynthesizedTexture> {
        let image = RgbaImage::from_raw(w as u32, h as u32, self.rgba).ok_or_else(|| Error::numerical("texture", "image buffer size mismatch"))?;
        let mut coverage = RgbaImage::new(w as u32, h as u32);
        for (px, &c) in coverage.pixels_mut().zip(&self.conf) {
            *px = Rgba([c, c, c, 255]);
        }
        Ok(SynthesizedTexture { image, coverage, states: self.states, owner: self.owner, report })
    }
}

/// Exact Euclidean nearest seed of every texel of a `w × h` grid (Felzenszwalb–Huttenlocher
/// distance transform with arg-min): `(seed index, squared distance)`, `(u32::MAX, u64::MAX)`
/// when there is no seed. Ties go to the upper seed in a column, then to the leftmost column.
fn nearest_seed(seed: &[bool], w: usize, h: usize) -> Vec<(u32, u64)> {
    const NONE: u32 = u32::MAX;
    // Column pass: nearest seed row in each column.
    let mut col = vec![NONE; w * h];
    for y in 0..h {
        let (prev, cur) = col.split_at_mut(y * w);
        let cur = &mut cur[..w];
        let prev = if y > 0 { Some(&prev[(y - 1) * w..]) } else { None };
        for x in 0..w {
            cur[x] = if seed[y * w + x] { y as u32 } else { prev.map_or(NONE, |p| p[x]) };
        }
    }
    for y in (0..h.saturating_sub(1)).rev() {
        let (cur, next) = col.split_at_mut((y + 1) * w);
        let cur = &mut cur[y * w..];
        for x in 0..w {
            let below = next[x];
            // Only a seed below row y can improve on the forward pass (nearest seed at or above).
            if below == NONE || below as usize <= y {
                continue;
            }
            let c = cur[x];
            if c == NONE || (below as usize - y) < (y - c as usize) {
                cur[x] = below;
            }
        }
    }
    // Row pass: lower envelope of parabolas f(q) + (x − q)².
    let mut out = vec![(NONE, u64::MAX); w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let crow = &col[y * w..(y + 1) * w];
        let f = |q: usize| -> f64 {
            let r = crow[q] as f64 - y as f64;
            r * r
        };
        let mut v: Vec<usize> = Vec::with_capacity(w);
        let mut z: Vec<f64> = Vec::with_capacity(w + 1);
        for (q, &cq) in crow.iter().enumerate() {
            if cq == NONE {
                continue;
            }
            let fq = f(q) + (q * q) as f64;
            loop {
                let Some(&p) = v.last() else {
                    v.push(q);
                    z.push(f64::NEG_INFINITY);
                    break;
                };
                let s = (fq - (f(p) + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
                if s <= *z.last().unwrap_or(&f64::NEG_INFINITY) {
                    v.pop();
                    z.pop();
                    if v.is_empty() {
                        v.push(q);
                        z.push(f64::NEG_INFINITY);
                        break;
                    }
                } else {
                    v.push(q);
                    z.push(s);
                    break;
                }
            }
        }
        if v.is_empty() {
            return;
        }
        let mut k = 0;
        for (x, o) in row.iter_mut().enumerate() {
            while k + 1 < v.len() && z[k + 1] < x as f64 {
                k += 1;
            }
            let q = v[k];
            let dy = crow[q] as i64 - y as i64;
            let dx = x as i64 - q as i64;
            *o = ((crow[q] as usize * w + q) as u32, (dx * dx + dy * dy) as u64);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit quad in z = 0 facing +z, UVs = xy.
    fn quad(z: f64, uv_scale: f64) -> Mesh {
        let mut m =
            Mesh::new(vec![DVec3::new(0.0, 0.0, z), DVec3::new(1.0, 0.0, z), DVec3::new(1.0, 1.0, z), DVec3::new(0.0, 1.0, z)], vec![[0, 1, 2], [0, 2, 3]]);
        m.uv = Some(UvChannel {
            coords: vec![DVec2::new(0.0, 0.0), DVec2::new(uv_scale, 0.0), DVec2::new(uv_scale, uv_scale), DVec2::new(0.0, uv_scale)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        });
        m
    }

    /// A texture whose colour encodes the texel: r = x, g = y, b = 7.
    fn coded(w: u32, h: u32) -> RgbaImage {
        RgbaImage::from_fn(w, h, |x, y| Rgba([x as u8, y as u8, 7, 255]))
    }

    #[test]
    fn quad_onto_identical_quad_maps_texels_exactly() {
        let target = quad(0.0, 1.0);
        let fitted = quad(0.001, 1.0); // slightly in front: lines hit both ways
        let tt = TextureTarget::new(&target, "quad").unwrap();
        let tex = coded(64, 64);
        let p = TextureParams { width: 64, height: 64, padding: 4, ..Default::default() };
        let s = synthesize_texture(&fitted, &tt, &tex, None, &p).unwrap();
        assert_eq!(s.report.layout_texels, 64 * 64);
        assert_eq!(s.report.covered_texels, 64 * 64);
        // Same layout and resolution: every texel samples exactly its own centre.
        for (a, b) in s.image.pixels().zip(tex.pixels()) {
            assert_eq!(a, b);
        }
        assert!(s.coverage.pixels().all(|p| p.0[0] > 240));
        // And the per-vertex transfer gives each corner its own UV.
        let v = transfer_vertex_uvs(&fitted, &tt, &CastParams::default()).unwrap();
        assert_eq!(v.hit_rate, 1.0);
        for (a, b) in v.uv.iter().zip(&fitted.uv.as_ref().unwrap().coords) {
            assert!((*a - *b).length() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn half_size_layout_maps_to_the_right_texels_and_pads() {
        // The fitted quad's UVs cover the lower-left quarter of the output; the target's the
        // whole texture. Output texel (x, y) of a 64² map ↔ target texel (2x + ½, 2y + ½ − 32·2…).
        let target = quad(0.0, 1.0);
        let fitted = quad(-0.002, 0.5);
        let tt = TextureTarget::new(&target, "quad").unwrap();
        let tex = RgbaImage::from_fn(64, 64, |x, y| Rgba([(x * 4) as u8, (y * 4) as u8, 50, 255]));
        let p = TextureParams { width: 64, height: 64, padding: 3, island_aware_sampling: false, ..Default::default() };
        let s = synthesize_texture(&fitted, &tt, &tex, None, &p).unwrap();
        assert_eq!(s.report.layout_texels, 32 * 32);
        assert_eq!(s.report.covered_texels, 32 * 32);
        // Output texel (x, 32 + y) has uv ((x+½)/64, 1 − (32+y+½)/64) ⇒ target uv ×2 ⇒ target
        // pixel coords (2x + 1, 2y + 1) − ½: bilinear average of texels 2x, 2x+1 → r = 4(2x+½).
        for y in 0..32u32 {
            for x in 0..32u32 {
                let px = s.image.get_pixel(x, 32 + y).0;
                assert_eq!(px[0] as f64, (4.0 * (2.0 * x as f64 + 0.5)).round(), "x {x} y {y}");
                assert_eq!(px[1] as f64, (4.0 * (2.0 * y as f64 + 0.5)).round());
                assert_eq!(px[3], 255);
            }
        }
        // Padding: 3 px to the right of and above the island, copied from the border.
        for y in 32..64u32 {
            for dx in 0..3u32 {
                assert_eq!(s.image.get_pixel(32 + dx, y), s.image.get_pixel(31, y));
            }
            assert_eq!(s.image.get_pixel(35, y).0, [0, 0, 0, 0]);
        }
        assert_eq!(s.image.get_pixel(5, 31), s.image.get_pixel(5, 32));
        assert_eq!(s.image.get_pixel(5, 29), s.image.get_pixel(5, 32));
        assert_eq!(s.image.get_pixel(5, 28).0, [0, 0, 0, 0]);
        // Diagonal corner, Euclidean: (2, 2) from the corner texel (31, 32) is within 3 px,
        // (3, 2) is not.
        assert_eq!(s.image.get_pixel(33, 30), s.image.get_pixel(31, 32));
        assert_eq!(s.image.get_pixel(33, 30).0[3], 255);
        assert_eq!(s.image.get_pixel(34, 30).0[3], 0);
        assert_eq!(s.report.padded_texels as usize, s.states.iter().filter(|&&t| t == TexelState::Padding).count());
    }

    /// Two UV islands with a gap between them; each side of the gap gets its own island's colour.
    #[test]
    fn padding_fills_seams_from_the_nearer_island() {
        // Two quads side by side in 3-D (x ∈ [0,1] and [1,2]); their UV islands are
        // u ∈ [0, 0.4] and [0.6, 1.0], a seam gap of 0.2 in the layout.
        let mut fitted = Mesh::new(
            vec![
                DVec3::new(0.0, 0.0, 0.0),
                DVec3::new(1.0, 0.0, 0.0),
                DVec3::new(1.0, 1.0, 0.0),
                DVec3::new(0.0, 1.0, 0.0),
                DVec3::new(2.0, 0.0, 0.0),
                DVec3::new(2.0, 1.0, 0.0),
            ],
            vec![[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]],
        );
        fitted.uv = Some(UvChannel {
            coords: vec![
                DVec2::new(0.0, 0.0),
                DVec2::new(0.4, 0.0),
                DVec2::new(0.4, 1.0),
                DVec2::new(0.0, 1.0),
                DVec2::new(0.6, 0.0),
                DVec2::new(1.0, 0.0),
                DVec2::new(1.0, 1.0),
                DVec2::new(0.6, 1.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]],
        });
        // Target: the same two quads, left one red, right one blue (target u < 0.5 red).
        let mut target = fitted.clone();
        target.uv = Some(UvChannel {
            coords: vec![DVec2::new(0.0, 0.0), DVec2::new(0.5, 0.0), DVec2::new(0.5, 1.0), DVec2::new(0.0, 1.0), DVec2::new(1.0, 0.0), DVec2::new(1.0, 1.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]],
        });
        let tex = RgbaImage::from_fn(64, 8, |x, _| if x < 32 { Rgba([255, 0, 0, 255]) } else { Rgba([0, 0, 255, 255]) });
        let tt = TextureTarget::new(&target, "two quads").unwrap();
        let p = TextureParams { width: 50, height: 50, padding: 16, ..Default::default() };
        let s = synthesize_texture(&fitted, &tt, &tex, None, &p).unwrap();
        // Islands: texels x < 20 and x ≥ 30; gap 20..30.
        assert_eq!(s.report.layout_texels, 40 * 50);
        for y in 0..50 {
            for x in 20..25 {
                assert_eq!(s.image.get_pixel(x, y).0, [255, 0, 0, 255], "({x},{y})");
            }
            for x in 25..30 {
                assert_eq!(s.image.get_pixel(x, y).0, [0, 0, 255, 255], "({x},{y})");
            }
        }
        // No texel is left black or transparent: the whole 50² is within 16 px of the layout.
        assert!(s.image.pixels().all(|p| p.0[3] == 255));
        assert!(s.image.pixels().all(|p| p.0 != [0, 0, 0, 255]));
    }

    #[test]
    fn uncovered_texels_take_the_fallback_or_the_nearest_colour() {
        // Target covers only x ∈ [0, 0.5] of the fitted quad.
        let fitted = quad(0.0, 1.0);
        let mut target = quad(0.0, 1.0);
        for p in &mut target.positions {
            p.x *= 0.5;
        }
        let tt = TextureTarget::new(&target, "half").unwrap();
        let tex = RgbaImage::from_pixel(8, 8, Rgba([10, 200, 30, 255]));
        let src = RgbaImage::from_pixel(4, 4, Rgba([1, 2, 3, 255]));
        let cast = CastParams { closest_fallback: None, ..Default::default() };
        let p = TextureParams { width: 32, height: 32, padding: 0, cast, ..Default::default() };
        let s = synthesize_texture(&fitted, &tt, &tex, Some(&src), &p).unwrap();
        assert_eq!(s.report.covered_texels + s.report.fallback_texels, 32 * 32);
        assert_eq!(s.report.covered_texels, 16 * 32);
        assert_eq!(s.image.get_pixel(5, 5).0, [10, 200, 30, 255]);
        assert_eq!(s.image.get_pixel(25, 5).0, [1, 2, 3, 255]);
        assert_eq!(s.coverage.get_pixel(25, 5).0[0], 0);
        // Without fallback: nearest covered colour.
        let p = TextureParams { fallback_to_source: false, ..p };
        let s = synthesize_texture(&fitted, &tt, &tex, Some(&src), &p).unwrap();
        assert_eq!(s.report.filled_texels, 16 * 32);
        assert!(s.image.pixels().all(|p| p.0 == [10, 200, 30, 255]));
    }

    #[test]
    fn normal_test_rejects_back_faces_and_distance_limits_hits() {
        let fitted = quad(0.0, 1.0);
        // A target facing −z (reversed winding) right behind: rejected by the normal test.
        let mut back = quad(-0.001, 1.0);
        for t in &mut back.triangles {
            t.swap(1, 2);
        }
        if let Some(uv) = &mut back.uv {
            for t in &mut uv.triangles {
                t.swap(1, 2);
            }
        }
        let tt = TextureTarget::new(&back, "back").unwrap();
        let lines_only = CastParams { closest_fallback: None, ..Default::default() };
        assert_eq!(transfer_vertex_uvs(&fitted, &tt, &lines_only).unwrap().hit_rate, 0.0);
        let v = transfer_vertex_uvs(&fitted, &tt, &CastParams { max_normal_angle: None, ..lines_only.clone() }).unwrap();
        assert_eq!(v.hit_rate, 1.0);
        assert!(v.face_area.iter().all(|&b| b) && v.closest.iter().all(|&b| !b));
        // The closest-point fallback (0.01 × √2) takes the back face 0.001 away.
        let v = transfer_vertex_uvs(&fitted, &tt, &CastParams::default()).unwrap();
        assert_eq!((v.hit_rate, v.line_hit_rate), (1.0, 0.0));
        assert!(v.closest.iter().all(|&b| b));
        for (a, b) in v.uv.iter().zip(&fitted.uv.as_ref().unwrap().coords) {
            assert!((*a - *b).length() < 1e-12, "{a} vs {b}");
        }
        // Too far: the quad 0.5 away is beyond 0.02 × diagonal (diagonal √2), and beyond the
        // fallback distance.
        let far = quad(0.5, 1.0);
        let tt = TextureTarget::new(&far, "far").unwrap();
        assert_eq!(transfer_vertex_uvs(&fitted, &tt, &CastParams::default()).unwrap().hit_rate, 0.0);
        assert_eq!(transfer_vertex_uvs(&fitted, &tt, &CastParams { max_distance_abs: Some(0.6), ..Default::default() }).unwrap().line_hit_rate, 1.0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mut no_uv = quad(0.0, 1.0);
        no_uv.uv = None;
        let e = TextureTarget::new(&no_uv, "scan.ply").err().unwrap().to_string();
        assert!(e.contains("scan.ply") && e.contains("texture coordinates"), "{e}");
        let target = quad(0.0, 1.0);
        let tt = TextureTarget::new(&target, "t").unwrap();
        let tex = coded(4, 4);
        let e = synthesize_texture(&no_uv, &tt, &tex, None, &TextureParams::default()).unwrap_err().to_string();
        assert!(e.contains("texture coordinates"), "{e}");
        let p = TextureParams { width: 0, ..Default::default() };
        assert!(synthesize_texture(&target, &tt, &tex, None, &p).unwrap_err().to_string().contains("width"));
        let p = TextureParams { height: MAX_TEXTURE_SIZE + 1, ..Default::default() };
        assert!(synthesize_texture(&target, &tt, &tex, None, &p).is_err());
        let p = TextureParams { cast: CastParams { max_distance: -1.0, ..Default::default() }, ..Default::default() };
        assert!(synthesize_texture(&target, &tt, &tex, None, &p).is_err());
        assert!(synthesize_texture(&target, &tt, &RgbaImage::new(0, 0), None, &TextureParams::default()).is_err());
    }

    #[test]
    fn nearest_seed_matches_brute_force() {
        let (w, h) = (37, 23);
        let mut s = vec![false; w * h];
        let mut r = 12345u64;
        for v in s.iter_mut() {
            r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            *v = (r >> 33).is_multiple_of(29);
        }
        let near = nearest_seed(&s, w, h);
        for y in 0..h {
            for x in 0..w {
                let best = (0..w * h)
                    .filter(|&j| s[j])
                    .map(|j| {
                        let (sx, sy) = ((j % w) as i64, (j / w) as i64);
                        ((sx - x as i64).pow(2) + (sy - y as i64).pow(2)) as u64
                    })
                    .min()
                    .unwrap();
                let (j, d2) = near[y * w + x];
                assert_eq!(d2, best, "({x},{y})");
                let (sx, sy) = ((j as usize % w) as i64, (j as usize / w) as i64);
                assert!(s[j as usize]);
                assert_eq!(((sx - x as i64).pow(2) + (sy - y as i64).pow(2)) as u64, d2);
            }
        }
        assert!(nearest_seed(&[false; 12], 4, 3).iter().all(|&(j, _)| j == u32::MAX));
    }

    #[test]
    fn same_bytes_on_one_and_two_threads() {
        // A wavy sheet with a non-trivial layout (two islands) onto a finer, shifted copy.
        let n = 40;
        let mut pos = Vec::new();
        let mut coords = Vec::new();
        for j in 0..=n {
            for i in 0..=n {
                let (x, y) = (i as f64 / n as f64, j as f64 / n as f64);
                pos.push(DVec3::new(x, y, 0.05 * (6.0 * x).sin() * (4.0 * y).cos()));
                coords.push(DVec2::new(if x < 0.5 { 0.9 * x } else { 0.1 + 0.9 * x }, y));
            }
        }
        let mut tris = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let a = (j * (n + 1) + i) as u32;
                tris.push([a, a + 1, a + n as u32 + 2]);
                tris.push([a, a + n as u32 + 2, a + n as u32 + 1]);
            }
        }
        let mut fitted = Mesh::new(pos.clone(), tris.clone());
        fitted.uv = Some(UvChannel { coords: coords.clone(), triangles: tris.clone() });
        let mut target = Mesh::new(pos.iter().map(|p| *p + DVec3::new(0.0, 0.0, 0.003)).collect(), tris.clone());
        target.uv = Some(UvChannel { coords: pos.iter().map(|p| DVec2::new(p.x, p.y)).collect(), triangles: tris });
        let tex = RgbaImage::from_fn(97, 61, |x, y| Rgba([(x * 7 % 256) as u8, (y * 13 % 256) as u8, ((x ^ y) % 256) as u8, 255]));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let tt = TextureTarget::new(&target, "t").unwrap();
                let p = TextureParams { width: 300, height: 200, padding: 8, ..Default::default() };
                let s = synthesize_texture(&fitted, &tt, &tex, None, &p).unwrap();
                let v = transfer_vertex_uvs(&fitted, &tt, &CastParams::default()).unwrap();
                (s.image.into_raw(), s.coverage.into_raw(), v.uv)
            })
        };
        let a = run(1);
        let b = run(2);
        assert!(a.0 == b.0 && a.1 == b.1 && a.2 == b.2);
    }
}
