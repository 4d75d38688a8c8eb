//! Bounding volume hierarchy over triangles: closest points and ray / line casts.
//!
//! One [`Bvh`] serves both kinds of query, as parry's `TriMesh` does:
//!
//! - [`Bvh::closest_point`]: the point of the triangle soup nearest to a query point (with the
//!   triangle, its barycentric coordinates and the distance), within a maximum distance;
//! - [`Bvh::ray_hit`]: the first hit along `origin + t·dir`, `t ∈ [t_min, t_max]`;
//! - [`Bvh::line_hit`]: the hit nearest to `origin` along the whole line, both directions,
//!   `|t| ≤ max_t` (`t` signed); [`Bvh::line_hit_filtered`] returns the nearest hit that a
//!   caller's predicate accepts (e.g. reject triangles whose normal disagrees);
//! - batch forms of each (rayon, order preserved).
//!
//! Spatial queries return `None` for "no hit". No query allocates (a fixed-size stack on the
//! machine stack); there is no global state.
//!
//! # Determinism
//!
//! Every query returns the lexicographic minimum over *all* triangles of
//! `(key, triangle index)`, where the key is the squared distance (closest point), `t` (ray) or
//! `|t|` (line), each computed by the same per-triangle function a brute-force loop would use.
//! Box pruning is provably conservative (below), and ties are broken by the lowest input triangle
//! index, so a result does not depend on the tree's shape, the traversal order or the number of
//! threads: it is bit-identical to the brute-force answer over all triangles.
//!
//! # Algorithms
//!
//! - **Build**: top-down binned SAH (16 bins per axis, all three axes), leaves of at most
//!   [`MAX_LEAF`] triangles, subtrees of more than a few thousand triangles built in parallel
//!   (`rayon::join`; the result is identical to a sequential build). From depth 32 on the build
//!   uses median splits, which bounds the depth (≤ 62 for any `u32` triangle count) and hence
//!   the fixed traversal stack. Degenerate (zero-area) triangles are kept: closest-point
//!   queries find them; rays never hit them (they have no interior). Triangles with a non-finite
//!   corner are dropped (see [`Bvh::len`]).
//! - **Closest point on a triangle**: the Voronoi-region method (Ericson, *Real-Time Collision
//!   Detection* §5.1.5). Degenerate triangles (corners collinear or coincident, `sin² θ < 1e-20`)
//!   fall back to the closest point on the three edges. The point is clamped into the corners'
//!   box (only rounding can leave it), which keeps box pruning exact (below).
//! - **Ray–triangle**: the watertight test of Woop, Benthin and Wald (JCGT 2013), in f64. The
//!   ray is sheared so that it runs along +z; each vertex is transformed once by a function of
//!   the vertex alone, and the three 2-D edge functions of a shared edge are exact negations of
//!   each other in floating point. When an edge function rounds to exactly 0 it is recomputed
//!   exactly (FMA error terms), so its *sign* is exact. A ray through a shared edge or vertex
//!   therefore hits at least one of the triangles sharing it (edges count as inside, so usually
//!   all of them, and the lowest index wins the tie); it can never slip between them.
//!   Möller–Trumbore lacks this guarantee: its per-triangle edge tests use differently rounded
//!   barycentrics, so rays along shared edges of a closed scan can fall through. Rays in the
//!   plane of a triangle (edge-on) and degenerate triangles give no hit.
//! - **Traversal**: depth-first, nearer child first, a fixed stack of deferred siblings with
//!   their entry key; a node is skipped when its key exceeds the best found so far, and the
//!   best shrinks as hits are found. Ray boxes use the slab test with `t` widened by a relative
//!   `1e-15` (Ize, *Robust BVH ray traversal*, JCGT 2013).
//! - **Batches** ([`Bvh::closest_points`], [`Bvh::line_hits`], …) of 2048 queries or more run in
//!   Morton order of their query points (sorted internally, results scattered back to input
//!   order), so that consecutive queries on a thread share cached nodes and triangles: 2–3×
//!   faster for incoherent input, a few percent of overhead for coherent input.
//!
//! # Layout and precision
//!
//! Nodes are 32 bytes: an `f32` box (rounded outward, then one more `f32` ulp outward, plus an
//! absolute pad of `2⁻³³ ×` the largest coordinate magnitude), a child/first-triangle index
//! and a triangle count. The two children of a node are siblings in one 64-byte-aligned pair,
//! so testing both boxes touches one cache line. Triangle corners are copied in leaf order,
//! contiguously, as `f64` (72 bytes per triangle, plus a 4-byte input index). Every result
//! (points, distances, `t`, barycentrics) is computed in `f64` from the original coordinates;
//! the `f32` boxes only decide which triangles to test, and because they strictly contain the
//! `f64` triangles (and the slab test is widened) they never wrongly prune one.
//! Why pruning is exact for closest points: the computed closest point lies in the triangle's
//! corner box ⊆ the node box, and IEEE rounding is monotone, so the computed box distance is
//! never larger than the computed triangle distance. For rays the pad absorbs the rounding of
//! the triangle test for origins within about 10⁵ scene sizes of the mesh.
//!
//! Indices: `triangle` in every result is the index into the `triangles` slice given to
//! [`Bvh::new`]; barycentrics `(w0, w1, w2)` refer to its corners `a, b, c` and sum to 1 (up to
//! rounding): `point = w0·a + w1·b + w2·c`.

// `!(x > 0.0)` and friends are deliberate: they are also true for NaN, which must be rejected.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use glam::DVec3;
use rayon::prelude::*;

use crate::mesh::{Aabb, Mesh};

/// Most triangles in a leaf.
pub const MAX_LEAF: usize = 8;
/// SAH bins per axis.
const BINS: usize = 16;
/// Depth from which the build uses median splits (bounds the depth to ≤ 62).
const SAH_MAX_DEPTH: usize = 32;
/// Traversal stack entries (deferred siblings); must exceed the tree depth.
const STACK: usize = 64;
/// Subtrees with more triangles than this are built in parallel.
const PAR_BUILD: usize = 4096;
/// Relative cost of a traversal step (two box tests) against one triangle test, for the SAH.
const C_TRAV: f64 = 3.0;
/// Relative widening of ray–box parameter intervals (≥ 2γ₃ of Ize 2013).
const SLAB_WIDEN: f64 = 1e-15;
/// Batches at least this large run in Morton order of their query points.
const BATCH_SORT_MIN: usize = 2048;
/// Below this `sin²` of the corner angle a triangle is treated as degenerate (edges only).
const DEGENERATE_SIN2: f64 = 1e-20;

/// Closest point on the triangles to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestPoint {
    /// The closest point (on triangle `triangle`).
    pub point: DVec3,
    /// Index of the triangle in the input `triangles`.
    pub triangle: u32,
    /// Barycentric coordinates `(w0, w1, w2)` of `point` w.r.t. the triangle's corners.
    pub barycentric: DVec3,
    /// Euclidean distance from the query to `point`.
    pub distance: f64,
}

/// A ray or line hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Ray parameter: the hit is at `origin + t·dir` (units of `dir`; signed for lines).
    pub t: f64,
    /// The hit point, interpolated on the triangle from `barycentric`.
    pub point: DVec3,
    /// Index of the triangle in the input `triangles`.
    pub triangle: u32,
    /// Barycentric coordinates `(w0, w1, w2)` of `point` w.r.t. the triangle's corners.
    pub barycentric: DVec3,
}

/// A node: `f32` box rounded outward (`bb[0]` min corner, `bb[1]` max corner). Interior
/// (`count == 0`): the children are the node pair `index`. Leaf: triangles
/// `index .. index + count` in leaf order.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C)]
struct Node {
    bb: [[f32; 3]; 2],
    index: u32,
    count: u32,
}

/// Two sibling nodes on one cache line.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(64))]
struct NodePair([Node; 2]);

const _: () = assert!(std::mem::size_of::<Node>() == 32 && std::mem::size_of::<NodePair>() == 64);

/// BVH over a triangle soup; owns a copy of the corners, in leaf order. See the module docs.
#[derive(Clone)]
pub struct Bvh {
    /// Node pairs; the root is node 0 (slot 0 of pair 0, slot 1 unused).
    pairs: Vec<NodePair>,
    /// Triangle corners in leaf order.
    tris: Vec<[DVec3; 3]>,
    /// Input index of each triangle in leaf order.
    ids: Vec<u32>,
    /// Exact (`f64`) bounds of the indexed triangles.
    bounds: Aabb,
}

impl std::fmt::Debug for Bvh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bvh").field("triangles", &self.tris.len()).field("node_pairs", &self.pairs.len()).field("bounds", &self.bounds).finish()
    }
}

// ---------------------------------------------------------------------------------------------
// Build

/// A triangle's box and centroid during the build.
struct Prim {
    lo: DVec3,
    hi: DVec3,
    c: DVec3,
}

/// Build tree (before flattening). Leaf ranges are positions in the permuted index array.
enum BNode {
    Leaf { lo: DVec3, hi: DVec3, start: usize, count: usize },
    Inner { lo: DVec3, hi: DVec3, kids: Box<[BNode; 2]> },
}

#[inline]
fn half_area(lo: DVec3, hi: DVec3) -> f64 {
    let d = (hi - lo).max(DVec3::ZERO);
    d.x * d.y + d.y * d.z + d.z * d.x
}

#[inline]
fn bin_of(c: f64, lo: f64, scale: f64) -> usize {
    (((c - lo) * scale) as usize).min(BINS - 1)
}

/// Nodes with more triangles than this are binned in parallel.
const PAR_BINNING: usize = 1 << 16;

/// SAH bins of a set of triangles, per axis: counts and bounds.
struct Bins {
    cnt: [[usize; BINS]; 3],
    lo: [[DVec3; BINS]; 3],
    hi: [[DVec3; BINS]; 3],
}

impl Bins {
    fn empty() -> Bins {
        Bins { cnt: [[0; BINS]; 3], lo: [[DVec3::INFINITY; BINS]; 3], hi: [[DVec3::NEG_INFINITY; BINS]; 3] }
    }

    /// Bins of `idx` on every axis with a non-zero scale.
    fn of(prims: &[Prim], idx: &[u32], clo: DVec3, scales: &[f64; 3]) -> Bins {
        let mut b = Bins::empty();
        for &k in idx {
            let p = &prims[k as usize];
            for axis in 0..3 {
                if scales[axis] > 0.0 {
                    let i = bin_of(p.c[axis], clo[axis], scales[axis]);
                    b.cnt[axis][i] += 1;
                    b.lo[axis][i] = b.lo[axis][i].min(p.lo);
                    b.hi[axis][i] = b.hi[axis][i].max(p.hi);
                }
            }
        }
        b
    }

    fn merge(mut a: Bins, b: Bins) -> Bins {
        for axis in 0..3 {
            for i in 0..BINS {
                a.cnt[axis][i] += b.cnt[axis][i];
                a.lo[axis][i] = a.lo[axis][i].min(b.lo[axis][i]);
                a.hi[axis][i] = a.hi[axis][i].max(b.hi[axis][i]);
            }
        }
        a
    }
}

/// Chooses where to split `idx` (already reordered so that the split is at the returned
/// position), or `None` for a leaf.
fn split(prims: &[Prim], idx: &mut [u32], lo: DVec3, hi: DVec3, clo: DVec3, chi: DVec3, depth: usize) -> Option<usize> {
    let n = idx.len();
    if n <= 1 {
        return None;
    }
    let ext = chi - clo;
    if depth >= SAH_MAX_DEPTH {
        if n <= MAX_LEAF {
            return None;
        }
        // Median split on the longest centroid axis: bounds the depth whatever the input.
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        let mid = n / 2;
        idx.select_nth_unstable_by(mid, |&a, &b| prims[a as usize].c[axis].total_cmp(&prims[b as usize].c[axis]).then(a.cmp(&b)));
        return Some(mid);
    }

    // Binned SAH over the three axes: one pass over the triangles bins all three (in parallel
    // for large nodes; counts and box unions are exact, so the bins do not depend on it).
    let mut best: Option<(f64, usize, usize, f64)> = None; // (cost, axis, split bin, scale)
    let scales: [f64; 3] = std::array::from_fn(|a| if ext[a] > 0.0 { BINS as f64 / ext[a] } else { 0.0 });
    let bins = if n > PAR_BINNING {
        idx.par_chunks(PAR_BINNING / 4).map(|c| Bins::of(prims, c, clo, &scales)).reduce(Bins::empty, Bins::merge)
    } else {
        Bins::of(prims, idx, clo, &scales)
    };
    for axis in 0..3 {
        if !(ext[axis] > 0.0) {
            continue;
        }
        let scale = scales[axis];
        let (cnt, blo, bhi) = (&bins.cnt[axis], &bins.lo[axis], &bins.hi[axis]);
        // right[s]: bins s.. ; split s puts bins 0..s left.
        let mut r_area = [0.0f64; BINS];
        let mut r_cnt = [0usize; BINS];
        let (mut rl, mut rh, mut rc) = (DVec3::INFINITY, DVec3::NEG_INFINITY, 0usize);
        for s in (1..BINS).rev() {
            rl = rl.min(blo[s]);
            rh = rh.max(bhi[s]);
            rc += cnt[s];
            r_area[s] = half_area(rl, rh);
            r_cnt[s] = rc;
        }
        let (mut ll, mut lh, mut lc) = (DVec3::INFINITY, DVec3::NEG_INFINITY, 0usize);
        for s in 1..BINS {
            ll = ll.min(blo[s - 1]);
            lh = lh.max(bhi[s - 1]);
            lc += cnt[s - 1];
            if lc == 0 || r_cnt[s] == 0 {
                continue;
            }
            let cost = half_area(ll, lh) * lc as f64 + r_area[s] * r_cnt[s] as f64;
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, axis, s, scale));
            }
        }
    }

    let Some((cost, axis, s, scale)) = best else {
        // All centroids coincide: no spatial split separates them.
        return if n <= MAX_LEAF { None } else { Some(n / 2) };
    };
    if n <= MAX_LEAF {
        let area = half_area(lo, hi);
        if !(area > 0.0) || n as f64 <= C_TRAV + cost / area {
            return None;
        }
    }
    // Partition by bin (the same function as the binning, so the counts match).
    let (mut i, mut j) = (0usize, n);
    while i < j {
        if bin_of(prims[idx[i] as usize].c[axis], clo[axis], scale) < s {
            i += 1;
        } else {
            j -= 1;
            idx.swap(i, j);
        }
    }
    if i == 0 || i == n { Some(n / 2) } else { Some(i) }
}

fn build_rec(prims: &[Prim], idx: &mut [u32], offset: usize, depth: usize) -> BNode {
    let (mut lo, mut hi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
    let (mut clo, mut chi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
    for &k in idx.iter() {
        let p = &prims[k as usize];
        lo = lo.min(p.lo);
        hi = hi.max(p.hi);
        clo = clo.min(p.c);
        chi = chi.max(p.c);
    }
    let n = idx.len();
    match split(prims, idx, lo, hi, clo, chi, depth) {
        None => BNode::Leaf { lo, hi, start: offset, count: n },
        Some(mid) => {
            let (l, r) = idx.split_at_mut(mid);
            let (a, b) = if n > PAR_BUILD {
                rayon::join(|| build_rec(prims, l, offset, depth + 1), || build_rec(prims, r, offset + mid, depth + 1))
            } else {
                (build_rec(prims, l, offset, depth + 1), build_rec(prims, r, offset + mid, depth + 1))
            };
            BNode::Inner { lo, hi, kids: Box::new([a, b]) }
        }
    }
}

/// Largest `f32` not above `x` (then one more ulp down).
#[inline]
fn f32_down(x: f64) -> f32 {
    let f = x as f32;
    let f = if f as f64 > x { f.next_down() } else { f };
    f.next_down()
}

/// Smallest `f32` not below `x` (then one more ulp up).
#[inline]
fn f32_up(x: f64) -> f32 {
    let f = x as f32;
    let f = if (f as f64) < x { f.next_up() } else { f };
    f.next_up()
}

fn make_node(lo: DVec3, hi: DVec3, pad: f64, index: u32, count: u32) -> Node {
    let lo = lo - DVec3::splat(pad);
    let hi = hi + DVec3::splat(pad);
    Node { bb: [[f32_down(lo.x), f32_down(lo.y), f32_down(lo.z)], [f32_up(hi.x), f32_up(hi.y), f32_up(hi.z)]], index, count }
}

/// Writes `b` into node `slot`, allocating child pairs depth-first. Returns the subtree depth.
fn flatten(b: &BNode, slot: usize, pairs: &mut Vec<NodePair>, pad: f64) -> usize {
    match b {
        BNode::Leaf { lo, hi, start, count } => {
            pairs[slot / 2].0[slot % 2] = make_node(*lo, *hi, pad, *start as u32, *count as u32);
            0
        }
        BNode::Inner { lo, hi, kids } => {
            let p = pairs.len();
            pairs.push(NodePair::default());
            pairs[slot / 2].0[slot % 2] = make_node(*lo, *hi, pad, p as u32, 0);
            let d0 = flatten(&kids[0], 2 * p, pairs, pad);
            let d1 = flatten(&kids[1], 2 * p + 1, pairs, pad);
            1 + d0.max(d1)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Per-triangle primitives

/// Closest point on segment `a b` to `p`: `(point, s)` with `point = a + s (b − a)`.
#[inline]
fn closest_on_segment(p: DVec3, a: DVec3, b: DVec3) -> (DVec3, f64) {
    let ab = b - a;
    let l2 = ab.length_squared();
    let s = if l2 > 0.0 { ((p - a).dot(ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (a + ab * s, s)
}

/// Closest point on the edges of triangle `a b c` (for degenerate triangles).
fn closest_on_edges(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> (DVec3, DVec3) {
    let (q0, s0) = closest_on_segment(p, a, b);
    let (q1, s1) = closest_on_segment(p, b, c);
    let (q2, s2) = closest_on_segment(p, c, a);
    let (d0, d1, d2) = ((p - q0).length_squared(), (p - q1).length_squared(), (p - q2).length_squared());
    if d0 <= d1 && d0 <= d2 {
        (q0, DVec3::new(1.0 - s0, s0, 0.0))
    } else if d1 <= d2 {
        (q1, DVec3::new(0.0, 1.0 - s1, s1))
    } else {
        (q2, DVec3::new(s2, 0.0, 1.0 - s2))
    }
}

/// Closest point on triangle `a b c` to `p` and its barycentric coordinates (Voronoi regions,
/// Ericson §5.1.5; degenerate triangles use their edges). The point lies in the corners' box.
pub fn closest_point_on_triangle(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> (DVec3, DVec3) {
    let (q, w) = closest_on_triangle_unclamped(p, a, b, c);
    (q.max(a.min(b).min(c)).min(a.max(b).max(c)), w)
}

#[inline]
fn closest_on_triangle_unclamped(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> (DVec3, DVec3) {
    let ab = b - a;
    let ac = c - a;
    let n2 = ab.cross(ac).length_squared();
    if !(n2 > DEGENERATE_SIN2 * ab.length_squared() * ac.length_squared()) {
        return closest_on_edges(p, a, b, c);
    }
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, DVec3::X);
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, DVec3::Y);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        if !v.is_finite() {
            return closest_on_edges(p, a, b, c);
        }
        return (a + ab * v, DVec3::new(1.0 - v, v, 0.0));
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, DVec3::Z);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        if !w.is_finite() {
            return closest_on_edges(p, a, b, c);
        }
        return (a + ac * w, DVec3::new(1.0 - w, 0.0, w));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        if !w.is_finite() {
            return closest_on_edges(p, a, b, c);
        }
        return (b + (c - b) * w, DVec3::new(0.0, 1.0 - w, w));
    }
    let denom = 1.0 / (va + vb + vc);
    let mut v = (vb * denom).max(0.0);
    let mut w = (vc * denom).max(0.0);
    if !(v.is_finite() && w.is_finite()) {
        return closest_on_edges(p, a, b, c);
    }
    if v + w > 1.0 {
        let s = 1.0 / (v + w);
        v *= s;
        w *= s;
    }
    (a + ab * v + ac * w, DVec3::new(1.0 - v - w, v, w))
}

/// `qx·py − qy·px` with an exact sign when it rounds to zero.
#[inline]
fn edge_fn(px: f64, py: f64, qx: f64, qy: f64) -> f64 {
    let p1 = qx * py;
    let p2 = qy * px;
    let d = p1 - p2;
    if d != 0.0 {
        return d;
    }
    // p1 == p2: the exact value is the difference of the products' rounding errors.
    qx.mul_add(py, -p1) - qy.mul_add(px, -p2)
}

/// A ray prepared for the watertight test and the slab test.
#[derive(Clone, Copy)]
struct RayPre {
    org: DVec3,
    /// Origin and inverse direction per axis, for the slab test.
    o: [f64; 3],
    inv: [f64; 3],
    /// Per axis: which box corner (0 min, 1 max) the ray enters that slab through.
    near: [usize; 3],
    kx: usize,
    ky: usize,
    kz: usize,
    sx: f64,
    sy: f64,
    sz: f64,
}

impl RayPre {
    fn new(org: DVec3, dir: DVec3) -> RayPre {
        let ad = dir.abs();
        let kz = if ad.x >= ad.y && ad.x >= ad.z {
            0
        } else if ad.y >= ad.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if dir[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        let inv = (DVec3::ONE / dir).to_array();
        RayPre {
            org,
            o: org.to_array(),
            inv,
            // Sign bit, not `< 0`: a −0 component has inverse −∞ and enters through the max side.
            near: inv.map(|v| v.is_sign_negative() as usize),
            kx,
            ky,
            kz,
            sx: dir[kx] / dir[kz],
            sy: dir[ky] / dir[kz],
            sz: 1.0 / dir[kz],
        }
    }

    /// The vertex in the ray's sheared frame (a function of the vertex alone: watertight).
    #[inline(always)]
    fn xf(&self, v: DVec3) -> (f64, f64, f64) {
        let d = (v - self.org).to_array();
        let z = d[self.kz];
        (d[self.kx] - self.sx * z, d[self.ky] - self.sy * z, self.sz * z)
    }

    /// Watertight ray–triangle test: `(t, U, V, W, 1/(U+V+W))`, barycentrics `(U,V,W)/det`.
    #[inline(always)]
    fn triangle(&self, tri: &[DVec3; 3]) -> Option<(f64, f64, f64, f64, f64)> {
        let (ax, ay, az) = self.xf(tri[0]);
        let (bx, by, bz) = self.xf(tri[1]);
        let (cx, cy, cz) = self.xf(tri[2]);
        let u = edge_fn(bx, by, cx, cy);
        let v = edge_fn(cx, cy, ax, ay);
        let w = edge_fn(ax, ay, bx, by);
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 || !det.is_finite() {
            return None;
        }
        let inv_det = 1.0 / det;
        let t = (u * az + v * bz + w * cz) * inv_det;
        Some((t, u, v, w, inv_det))
    }

    /// Parameter interval of the line inside the node's box, intersected with `[lower, upper]`
    /// and widened (Ize 2013); `near > far` when it misses. An axis whose slab test is 0·∞
    /// (origin on a slab plane of a ray parallel to it) gives NaN and is ignored: the compare-
    /// selects below keep the running value. Conservative either way.
    #[inline(always)]
    fn slab(&self, n: &Node, lower: f64, upper: f64) -> (f64, f64) {
        let mut near = lower;
        let mut far = upper;
        for k in 0..3 {
            let s = self.near[k] & 1;
            let t0 = (n.bb[s][k] as f64 - self.o[k]) * self.inv[k];
            let t1 = (n.bb[s ^ 1][k] as f64 - self.o[k]) * self.inv[k];
            near = if t0 > near { t0 } else { near };
            far = if t1 < far { t1 } else { far };
        }
        (near - near.abs() * SLAB_WIDEN, far + far.abs() * SLAB_WIDEN)
    }
}

/// A triangle hit during a cast: leaf slot, `t`, the unnormalised barycentrics `U, V, W` and
/// `1/(U+V+W)` of [`RayPre::triangle`].
type Candidate = (usize, f64, f64, f64, f64, f64);

/// `|t|` of the end of `[a, b]` nearest to 0 (0 when the interval contains it): how near a box
/// that a line crosses over `[a, b]` comes to the line's origin.
#[inline(always)]
fn nearest_abs_t(a: f64, b: f64) -> f64 {
    if a > 0.0 {
        a
    } else if b < 0.0 {
        -b
    } else {
        0.0
    }
}

/// Squared distance from `p` to the node's box (0 inside).
#[inline(always)]
fn box_dist2(n: &Node, p: DVec3) -> f64 {
    let [lo, hi] = n.bb.map(|c| DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64));
    (lo - p).max(p - hi).max(DVec3::ZERO).length_squared()
}

/// Spreads the low 21 bits of `x` to every third bit.
#[inline]
fn spread3(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | x << 32) & 0x1f_0000_0000_ffff;
    x = (x | x << 16) & 0x1f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    (x | x << 2) & 0x1249_2492_4924_9249
}

/// Morton (Z-order) key of `p` in a 2²¹-cell grid over `bounds` (NaN maps to cell 0).
#[inline]
fn morton_key(p: DVec3, bounds: &Aabb, scale: DVec3) -> u64 {
    let cells = ((1u64 << 21) - 1) as f64;
    let c = ((p - bounds.min) * scale).clamp(DVec3::ZERO, DVec3::splat(cells));
    spread3(c.x as u64) | spread3(c.y as u64) << 1 | spread3(c.z as u64) << 2
}

/// Indices `0..n` sorted by the Morton key of `points(i)` within `bounds` (ties by index), so
/// that consecutive entries are spatially close: a query order that shares cached tree nodes.
pub fn morton_order(n: usize, points: impl Fn(usize) -> DVec3 + Sync, bounds: Aabb) -> Vec<u32> {
    assert!(n <= u32::MAX as usize, "morton_order: too many points");
    let size = bounds.size();
    let cells = ((1u64 << 21) - 1) as f64;
    let scale = DVec3::select(size.cmpgt(DVec3::ZERO), DVec3::splat(cells) / size, DVec3::ZERO);
    let mut keys: Vec<(u64, u32)> = (0..n).into_par_iter().with_min_len(1024).map(|i| (morton_key(points(i), &bounds, scale), i as u32)).collect();
    keys.par_sort_unstable();
    keys.into_iter().map(|k| k.1).collect()
}

/// Runs `f(i)` for every `i` of `order` (a permutation of `0..n`) in parallel, in that order,
/// and returns the results by index `i`.
pub(crate) fn run_in_order<T: Send + Sync + Copy>(order: &[u32], f: impl Fn(usize) -> Option<T> + Sync) -> Vec<Option<T>> {
    let sorted: Vec<Option<T>> = order.par_iter().with_min_len(64).map(|&i| f(i as usize)).collect();
    let mut out = vec![None; order.len()];
    for (&i, r) in order.iter().zip(sorted) {
        out[i as usize] = r;
    }
    out
}

/// Runs `f(i)` for `i in 0..n` in parallel and returns the results in index order. With
/// `points` (one per query, `n` of them) and a large batch, the queries run in Morton order of
/// their points within `bounds`, so that consecutive queries on a thread touch the same nodes
/// and triangles (2–3× faster for incoherent input); each result is unchanged by the order.
pub(crate) fn run_batch<T: Send + Sync + Copy>(
    n: usize,
    points: impl Fn(usize) -> DVec3 + Sync,
    bounds: Aabb,
    f: impl Fn(usize) -> Option<T> + Sync,
) -> Vec<Option<T>> {
    if n < BATCH_SORT_MIN || n > u32::MAX as usize {
        return (0..n).into_par_iter().with_min_len(64).map(&f).collect();
    }
    run_in_order(&morton_order(n, points, bounds), f)
}

// ---------------------------------------------------------------------------------------------
// Queries

impl Bvh {
    /// Builds the BVH (binned SAH) over `triangles`, indices into `positions`.
    ///
    /// Handles no triangles (every query answers `None`) and degenerate triangles. Triangles
    /// with a non-finite corner are left out. Panics if an index is out of range or there are
    /// `u32::MAX` triangles or more.
    pub fn new(positions: &[DVec3], triangles: &[[u32; 3]]) -> Bvh {
        assert!(triangles.len() < u32::MAX as usize, "Bvh::new: too many triangles");
        let mut corners: Vec<[DVec3; 3]> = Vec::with_capacity(triangles.len());
        let mut orig: Vec<u32> = Vec::with_capacity(triangles.len());
        for (f, t) in triangles.iter().enumerate() {
            let c = [positions[t[0] as usize], positions[t[1] as usize], positions[t[2] as usize]];
            if c.iter().all(|v| v.is_finite()) {
                corners.push(c);
                orig.push(f as u32);
            }
        }
        if corners.is_empty() {
            return Bvh { pairs: Vec::new(), tris: Vec::new(), ids: Vec::new(), bounds: Aabb::EMPTY };
        }
        let prims: Vec<Prim> =
            corners.par_iter().with_min_len(4096).map(|&[a, b, c]| Prim { lo: a.min(b).min(c), hi: a.max(b).max(c), c: (a + b + c) / 3.0 }).collect();
        let mut bounds = Aabb::EMPTY;
        for p in &prims {
            bounds = bounds.union(Aabb { min: p.lo, max: p.hi });
        }
        let scale = bounds.min.abs().max(bounds.max.abs()).max_element();
        let pad = scale * (2.0f64).powi(-33);

        let mut idx: Vec<u32> = (0..prims.len() as u32).collect();
        let root = build_rec(&prims, &mut idx, 0, 0);
        let mut pairs = Vec::with_capacity(prims.len() / MAX_LEAF + 1);
        pairs.push(NodePair::default());
        let depth = flatten(&root, 0, &mut pairs, pad);
        assert!(depth < STACK, "Bvh::new: tree depth {depth} exceeds the traversal stack");
        drop(root);

        let tris = idx.iter().map(|&k| corners[k as usize]).collect();
        let ids = idx.iter().map(|&k| orig[k as usize]).collect();
        Bvh { pairs, tris, ids, bounds }
    }

    /// Builds the BVH over a mesh's triangles.
    pub fn from_mesh(mesh: &Mesh) -> Bvh {
        Bvh::new(&mesh.positions, &mesh.triangles)
    }

    /// Number of indexed triangles (the input triangles less those with a non-finite corner).
    pub fn len(&self) -> usize {
        self.tris.len()
    }

    /// True when no triangle is indexed (every query answers `None`).
    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// Exact bounds of the indexed triangles ([`Aabb::EMPTY`] when empty).
    pub fn bounds(&self) -> Aabb {
        self.bounds
    }

    #[inline(always)]
    fn node(&self, i: u32) -> &Node {
        &self.pairs[(i >> 1) as usize].0[(i & 1) as usize]
    }

    /// The hit record of a cast's best candidate; `sign` −1 turns the `t` of a backward hit
    /// (found along `dir`) into one along `−dir`.
    #[inline]
    fn hit(&self, (i, t, u, v, w, inv_det): Candidate, sign: f64) -> RayHit {
        let [a, b, c] = self.tris[i];
        let bary = DVec3::new(u * inv_det, v * inv_det, w * inv_det);
        RayHit { t: sign * t, point: a * bary.x + b * bary.y + c * bary.z, triangle: self.ids[i], barycentric: bary }
    }

    /// Closest point on any triangle to `p`, if one lies within `max_dist_abs` (inclusive;
    /// `f64::INFINITY` for no limit). `None` only if the BVH is empty, nothing is within
    /// `max_dist_abs`, or an argument is NaN / `max_dist_abs < 0`. Ties: lowest triangle index.
    pub fn closest_point(&self, p: DVec3, max_dist_abs: f64) -> Option<ClosestPoint> {
        if self.tris.is_empty() || !p.is_finite() || !(max_dist_abs >= 0.0) {
            return None;
        }
        let mut best_d2 = max_dist_abs * max_dist_abs;
        let mut best_tri = u32::MAX; // sentinel: nothing yet (ties with the limit accepted)
        let mut best_q = DVec3::ZERO;
        let mut best_w = DVec3::ZERO;
        let mut stack = [(0u32, 0.0f64); STACK];
        let mut sp = 0usize;
        let mut node = 0u32;
        if box_dist2(self.node(0), p) > best_d2 {
            return None;
        }
        loop {
            let nd = self.node(node);
            if nd.count > 0 {
                let start = nd.index as usize;
                for i in start..start + nd.count as usize {
                    let [a, b, c] = self.tris[i];
                    let (q, w) = closest_point_on_triangle(p, a, b, c);
                    let d2 = (p - q).length_squared();
                    let id = self.ids[i];
                    if d2 < best_d2 || (d2 == best_d2 && id < best_tri) {
                        best_d2 = d2;
                        best_tri = id;
                        best_q = q;
                        best_w = w;
                    }
                }
            } else {
                let c0 = nd.index * 2;
                let d0 = box_dist2(self.node(c0), p);
                let d1 = box_dist2(self.node(c0 + 1), p);
                let (near, dn, far, df) = if d1 < d0 { (c0 + 1, d1, c0, d0) } else { (c0, d0, c0 + 1, d1) };
                if dn <= best_d2 {
                    if df <= best_d2 {
                        stack[sp] = (far, df);
                        sp += 1;
                    }
                    node = near;
                    continue;
                }
            }
            loop {
                if sp == 0 {
                    return (best_tri != u32::MAX).then(|| ClosestPoint { point: best_q, triangle: best_tri, barycentric: best_w, distance: best_d2.sqrt() });
                }
                sp -= 1;
                let (n, d) = stack[sp];
                if d <= best_d2 {
                    node = n;
                    break;
                }
            }
        }
    }

    /// [`Bvh::closest_point`] for every query, in parallel (rayon), order preserved (large
    /// batches are processed in Morton order internally; results are identical).
    pub fn closest_points(&self, ps: &[DVec3], max_dist_abs: f64) -> Vec<Option<ClosestPoint>> {
        run_batch(ps.len(), |i| ps[i], self.bounds, |i| self.closest_point(ps[i], max_dist_abs))
    }

    /// First hit along `origin + t·dir` for `t ∈ [t_min, t_max]` (inclusive; `dir` need not be
    /// unit, `t` is in units of `dir`). `None` for no hit, an empty BVH, a zero or non-finite
    /// `dir`, or NaN bounds. Ties: lowest triangle index.
    pub fn ray_hit(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64) -> Option<RayHit> {
        self.cast::<false, _>(origin, dir, t_min, t_max, &|_, _| true)
    }

    /// Nearest hit along the whole line `origin + t·dir`, both directions, `|t| ≤ max_t`
    /// (inclusive); the returned `t` is signed. Ties in `|t|`: lowest triangle index.
    pub fn line_hit(&self, origin: DVec3, dir: DVec3, max_t: f64) -> Option<RayHit> {
        self.cast::<true, _>(origin, dir, -max_t, max_t, &|_, _| true)
    }

    /// [`Bvh::line_hit`] keeping only hits that `accept(triangle, t)` approves: the nearest
    /// accepted hit (e.g. reject triangles whose normal disagrees with the query's). `accept` is
    /// called only for hits that would improve the current best, in no specified order.
    pub fn line_hit_filtered(&self, origin: DVec3, dir: DVec3, max_t: f64, accept: impl Fn(u32, f64) -> bool) -> Option<RayHit> {
        self.cast::<true, _>(origin, dir, -max_t, max_t, &accept)
    }

    /// [`Bvh::ray_hit`] for every `(origins[i], dirs[i])` with the same `[t_min, t_max]`, in
    /// parallel, order preserved (large batches run in Morton order of the origins internally;
    /// results are identical). Panics if the slices differ in length.
    pub fn ray_hits(&self, origins: &[DVec3], dirs: &[DVec3], t_min: f64, t_max: f64) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "ray_hits: origins and dirs differ in length");
        run_batch(origins.len(), |i| origins[i], self.bounds, |i| self.ray_hit(origins[i], dirs[i], t_min, t_max))
    }

    /// Both first hits from `origin`: `(ray_hit(origin, dir, 0, t_max), ray_hit(origin, −dir, 0,
    /// t_max))`, bit-identical to the two calls, in one traversal that shares the nodes both
    /// rays pass through (the sheared-frame test of `−dir` is the exact negation of `dir`'s, so
    /// each triangle is tested once for both sides). The second hit's `t` is in units of `−dir`
    /// (non-negative).
    pub fn ray_hit_both_ways(&self, origin: DVec3, dir: DVec3, t_max: f64) -> (Option<RayHit>, Option<RayHit>) {
        if self.tris.is_empty() || !origin.is_finite() || !dir.is_finite() || dir == DVec3::ZERO || !(0.0 <= t_max) {
            return (None, None);
        }
        let pre = RayPre::new(origin, dir);
        // Per side: best key (t along that side's direction), triangle id, leaf slot, t, U, V, W, 1/det.
        let (mut kp, mut kn) = (t_max, t_max);
        let (mut tp, mut tn) = (u32::MAX, u32::MAX);
        let mut bp: Option<Candidate> = None;
        let mut bn: Option<Candidate> = None;
        let mut stack = [(0u32, 0.0f64, 0.0f64); STACK];
        let mut sp = 0usize;
        let (a, b) = pre.slab(self.node(0), -kn, kp);
        if !(a <= b) {
            return (None, None);
        }
        let mut node = 0u32;
        loop {
            let nd = self.node(node);
            if nd.count > 0 {
                let start = nd.index as usize;
                for i in start..start + nd.count as usize {
                    if let Some((t, u, v, w, inv_det)) = pre.triangle(&self.tris[i]) {
                        let id = self.ids[i];
                        if t >= 0.0 && (t < kp || (t == kp && id < tp)) {
                            kp = t;
                            tp = id;
                            bp = Some((i, t, u, v, w, inv_det));
                        }
                        if t <= 0.0 && (-t < kn || (-t == kn && id < tn)) {
                            kn = -t;
                            tn = id;
                            bn = Some((i, t, u, v, w, inv_det));
                        }
                    }
                }
            } else {
                let c0 = nd.index * 2;
                let (a0, b0) = pre.slab(self.node(c0), -kn, kp);
                let (a1, b1) = pre.slab(self.node(c0 + 1), -kn, kp);
                let v0 = a0 <= b0;
                let v1 = a1 <= b1;
                if v0 || v1 {
                    if v0 && v1 {
                        // Nearer to the origin first (|t| of the interval's closest end).
                        let (near, far, fa, fb) = if nearest_abs_t(a1, b1) < nearest_abs_t(a0, b0) { (c0 + 1, c0, a0, b0) } else { (c0, c0 + 1, a1, b1) };
                        stack[sp] = (far, fa, fb);
                        sp += 1;
                        node = near;
                    } else {
                        node = if v0 { c0 } else { c0 + 1 };
                    }
                    continue;
                }
            }
            loop {
                if sp == 0 {
                    return (bp.map(|c| self.hit(c, 1.0)), bn.map(|c| self.hit(c, -1.0)));
                }
                sp -= 1;
                let (n, a, b) = stack[sp];
                // Still overlapping the shrinking interval [−kn, kp]? (Conservative: a, b were
                // computed against a wider one.)
                if a <= kp && b >= -kn {
                    node = n;
                    break;
                }
            }
        }
    }

    /// [`Bvh::ray_hit_both_ways`] for every `(origins[i], dirs[i])`, in parallel, order preserved
    /// (Morton order internally for large batches). Panics if the slices differ in length.
    pub fn ray_hits_both_ways(&self, origins: &[DVec3], dirs: &[DVec3], t_max: f64) -> Vec<(Option<RayHit>, Option<RayHit>)> {
        assert_eq!(origins.len(), dirs.len(), "ray_hits_both_ways: origins and dirs differ in length");
        run_batch(origins.len(), |i| origins[i], self.bounds, |i| Some(self.ray_hit_both_ways(origins[i], dirs[i], t_max)))
            .into_iter()
            .map(|r| r.unwrap_or((None, None)))
            .collect()
    }

    /// [`Bvh::line_hit`] for every `(origins[i], dirs[i])`, in parallel, order preserved (large
    /// batches run in Morton order of the origins internally; results are identical).
    /// Panics if the slices differ in length.
    pub fn line_hits(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits: origins and dirs differ in length");
        run_batch(origins.len(), |i| origins[i], self.bounds, |i| self.line_hit(origins[i], dirs[i], max_t))
    }

    /// [`Bvh::line_hit_filtered`] for every query; `accept(query, triangle, t)` gets the query's
    /// index. Parallel, order preserved. Panics if the slices differ in length.
    pub fn line_hits_filtered(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64, accept: impl Fn(usize, u32, f64) -> bool + Sync) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits_filtered: origins and dirs differ in length");
        run_batch(origins.len(), |i| origins[i], self.bounds, |q| self.cast::<true, _>(origins[q], dirs[q], -max_t, max_t, &|f, t| accept(q, f, t)))
    }

    /// Ray (`LINE = false`: key `t`, `t ∈ [lo, hi]`) or line (`LINE = true`: key `|t|`,
    /// `|t| ≤ hi`, `lo = −hi`) traversal, nearest accepted hit.
    #[inline(always)]
    fn cast<const LINE: bool, F: Fn(u32, f64) -> bool>(&self, org: DVec3, dir: DVec3, lo: f64, hi: f64, accept: &F) -> Option<RayHit> {
        if self.tris.is_empty() || !org.is_finite() || !dir.is_finite() || dir == DVec3::ZERO || !(lo <= hi) {
            return None;
        }
        let pre = RayPre::new(org, dir);
        let mut best_key = hi;
        let mut best_tri = u32::MAX;
        let mut best: Option<Candidate> = None;

        // Entry key of a node's box for the current best, NaN when it can be skipped.
        let enter = |n: &Node, best_key: f64| -> f64 {
            let (a, b) = pre.slab(n, if LINE { -best_key } else { lo }, best_key);
            if !(a <= b) {
                f64::NAN
            } else if !LINE {
                a
            } else {
                nearest_abs_t(a, b)
            }
        };

        let mut stack = [(0u32, 0.0f64); STACK];
        let mut sp = 0usize;
        let mut node = 0u32;
        if !(enter(self.node(0), best_key) <= best_key) {
            return None;
        }
        loop {
            let nd = self.node(node);
            if nd.count > 0 {
                let start = nd.index as usize;
                for i in start..start + nd.count as usize {
                    if let Some((t, u, v, w, inv_det)) = pre.triangle(&self.tris[i]) {
                        let key = if LINE { t.abs() } else { t };
                        let id = self.ids[i];
                        if (LINE || t >= lo) && (key < best_key || (key == best_key && id < best_tri)) && accept(id, t) {
                            best_key = key;
                            best_tri = id;
                            best = Some((i, t, u, v, w, inv_det));
                        }
                    }
                }
            } else {
                let c0 = nd.index * 2;
                let k0 = enter(self.node(c0), best_key);
                let k1 = enter(self.node(c0 + 1), best_key);
                let v0 = k0 <= best_key;
                let v1 = k1 <= best_key;
                if v0 || v1 {
                    if v0 && v1 {
                        let (near, far, kf) = if k1 < k0 { (c0 + 1, c0, k0) } else { (c0, c0 + 1, k1) };
                        stack[sp] = (far, kf);
                        sp += 1;
                        node = near;
                    } else {
                        node = if v0 { c0 } else { c0 + 1 };
                    }
                    continue;
                }
            }
            loop {
                if sp == 0 {
                    return best.map(|c| self.hit(c, 1.0));
                }
                sp -= 1;
                let (n, k) = stack[sp];
                if k <= best_key {
                    node = n;
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const A: DVec3 = DVec3::ZERO;
    const B: DVec3 = DVec3::X;
    const C: DVec3 = DVec3::Y;

    fn one_triangle() -> Bvh {
        Bvh::new(&[A, B, C], &[[0, 1, 2]])
    }

    fn close(a: DVec3, b: DVec3) -> bool {
        (a - b).length() <= 1e-12 * (1.0 + a.length())
    }

    // ---- hand-computed cases -----------------------------------------------------------

    #[test]
    fn node_layout_is_compact() {
        assert_eq!(std::mem::size_of::<Node>(), 32);
        assert_eq!(std::mem::align_of::<NodePair>(), 64);
    }

    #[test]
    fn closest_point_interior_edge_vertex() {
        let bvh = one_triangle();
        // Above the interior.
        let r = bvh.closest_point(DVec3::new(0.25, 0.25, 1.0), f64::INFINITY).unwrap();
        assert!(close(r.point, DVec3::new(0.25, 0.25, 0.0)), "{r:?}");
        assert!(close(r.barycentric, DVec3::new(0.5, 0.25, 0.25)), "{r:?}");
        assert!((r.distance - 1.0).abs() < 1e-15 && r.triangle == 0);
        // Near edge ab (y < 0).
        let r = bvh.closest_point(DVec3::new(0.5, -1.0, 0.5), f64::INFINITY).unwrap();
        assert!(close(r.point, DVec3::new(0.5, 0.0, 0.0)) && close(r.barycentric, DVec3::new(0.5, 0.5, 0.0)), "{r:?}");
        assert!((r.distance - 1.25f64.sqrt()).abs() < 1e-15);
        // Near the hypotenuse bc.
        let r = bvh.closest_point(DVec3::new(1.0, 1.0, 0.0), f64::INFINITY).unwrap();
        assert!(close(r.point, DVec3::new(0.5, 0.5, 0.0)) && close(r.barycentric, DVec3::new(0.0, 0.5, 0.5)), "{r:?}");
        assert!((r.distance - 0.5f64.sqrt()).abs() < 1e-15);
        // Near edge ca (x < 0).
        let r = bvh.closest_point(DVec3::new(-2.0, 0.75, -1.0), f64::INFINITY).unwrap();
        assert!(close(r.point, DVec3::new(0.0, 0.75, 0.0)) && close(r.barycentric, DVec3::new(0.25, 0.0, 0.75)), "{r:?}");
        // Near the vertices.
        let r = bvh.closest_point(DVec3::new(-1.0, -1.0, 0.0), f64::INFINITY).unwrap();
        assert_eq!((r.point, r.barycentric), (A, DVec3::X));
        assert!((r.distance - 2f64.sqrt()).abs() < 1e-15);
        let r = bvh.closest_point(DVec3::new(2.0, -1.0, 0.3), f64::INFINITY).unwrap();
        assert_eq!((r.point, r.barycentric), (B, DVec3::Y));
        let r = bvh.closest_point(DVec3::new(-0.1, 3.0, 0.0), f64::INFINITY).unwrap();
        assert_eq!((r.point, r.barycentric), (C, DVec3::Z));
        // On the triangle itself.
        let r = bvh.closest_point(DVec3::new(0.1, 0.2, 0.0), f64::INFINITY).unwrap();
        assert!(r.distance < 1e-15, "{r:?}");
    }

    #[test]
    fn closest_point_on_degenerate_triangles() {
        // Collinear corners: the closest point on the segments.
        let p = [DVec3::ZERO, DVec3::X, 2.0 * DVec3::X, DVec3::new(5.0, 5.0, 5.0)];
        let bvh = Bvh::new(&p, &[[0, 1, 2]]);
        let r = bvh.closest_point(DVec3::new(1.5, 1.0, 0.0), f64::INFINITY).unwrap();
        assert!(close(r.point, DVec3::new(1.5, 0.0, 0.0)) && (r.distance - 1.0).abs() < 1e-15, "{r:?}");
        let w = r.barycentric;
        assert!(close(w.x * p[0] + w.y * p[1] + w.z * p[2], r.point) && (w.element_sum() - 1.0).abs() < 1e-15);
        // All corners coincide.
        let bvh = Bvh::new(&p, &[[3, 3, 3]]);
        let r = bvh.closest_point(DVec3::new(5.0, 5.0, 6.0), f64::INFINITY).unwrap();
        assert_eq!(r.point, p[3]);
        assert_eq!(r.distance, 1.0);
        assert!((r.barycentric.element_sum() - 1.0).abs() < 1e-15);
        // Rays never hit a zero-area triangle.
        assert!(bvh.line_hit(DVec3::new(5.0, 5.0, 6.0), -DVec3::Z, 10.0).is_none());
    }

    #[test]
    fn max_distance_is_respected_and_inclusive() {
        let bvh = one_triangle();
        let p = DVec3::new(0.25, 0.25, 1.0);
        assert!(bvh.closest_point(p, 0.99).is_none());
        assert_eq!(bvh.closest_point(p, 1.0).unwrap().distance, 1.0);
        assert!(bvh.closest_point(p, -1.0).is_none());
        assert!(bvh.closest_point(p, f64::NAN).is_none());
        assert!(bvh.closest_point(DVec3::splat(f64::NAN), 1.0).is_none());
    }

    #[test]
    fn empty_bvh_answers_none() {
        for bvh in [Bvh::new(&[], &[]), Bvh::new(&[DVec3::splat(f64::NAN), B, C], &[[0, 1, 2]])] {
            assert!(bvh.is_empty());
            assert_eq!(bvh.len(), 0);
            assert_eq!(bvh.bounds(), Aabb::EMPTY);
            assert!(bvh.closest_point(DVec3::ZERO, f64::INFINITY).is_none());
            assert!(bvh.ray_hit(DVec3::ZERO, DVec3::Z, 0.0, f64::INFINITY).is_none());
            assert!(bvh.line_hit(DVec3::ZERO, DVec3::Z, f64::INFINITY).is_none());
            assert_eq!(bvh.closest_points(&[DVec3::ZERO; 3], 1.0), vec![None; 3]);
            assert_eq!(bvh.line_hits(&[DVec3::ZERO; 2], &[DVec3::Z; 2], 1.0), vec![None; 2]);
        }
        let bvh = Bvh::from_mesh(&Mesh::default());
        assert!(bvh.is_empty());
    }

    #[test]
    fn ray_hits_at_known_t() {
        let bvh = one_triangle();
        let o = DVec3::new(0.25, 0.25, 2.0);
        let d = DVec3::new(0.0, 0.0, -2.0); // not unit: t in units of dir
        let h = bvh.ray_hit(o, d, 0.0, f64::INFINITY).unwrap();
        assert_eq!(h.t, 1.0);
        assert!(close(h.point, DVec3::new(0.25, 0.25, 0.0)) && close(h.barycentric, DVec3::new(0.5, 0.25, 0.25)), "{h:?}");
        assert_eq!(h.triangle, 0);
        // Interval bounds are inclusive and respected.
        assert!(bvh.ray_hit(o, d, 0.0, 0.99).is_none());
        assert!(bvh.ray_hit(o, d, 1.01, 5.0).is_none());
        assert_eq!(bvh.ray_hit(o, d, 1.0, 1.0).unwrap().t, 1.0);
        // Behind the origin: no ray hit, but a line hit at negative t.
        assert!(bvh.ray_hit(o, -d, 0.0, f64::INFINITY).is_none());
        assert_eq!(bvh.line_hit(o, -d, 10.0).unwrap().t, -1.0);
        // Oblique ray, both windings.
        let h = bvh.ray_hit(DVec3::new(0.0, 0.0, -1.0), DVec3::new(0.2, 0.3, 1.0), 0.0, 2.0).unwrap();
        assert!((h.t - 1.0).abs() < 1e-15 && close(h.point, DVec3::new(0.2, 0.3, 0.0)), "{h:?}");
        // Misses outside the triangle.
        assert!(bvh.ray_hit(DVec3::new(0.6, 0.6, 1.0), -DVec3::Z, 0.0, 10.0).is_none());
        // Degenerate arguments.
        assert!(bvh.ray_hit(o, DVec3::ZERO, 0.0, 10.0).is_none());
        assert!(bvh.ray_hit(o, d, 2.0, 1.0).is_none());
        assert!(bvh.ray_hit(o, d, f64::NAN, 1.0).is_none());
    }

    #[test]
    fn ray_parallel_to_triangle_misses() {
        let bvh = one_triangle();
        assert!(bvh.ray_hit(DVec3::new(-1.0, 0.2, 0.5), DVec3::X, f64::NEG_INFINITY, f64::INFINITY).is_none());
        assert!(bvh.line_hit(DVec3::new(-1.0, 0.2, -0.5), DVec3::new(1.0, 0.3, 0.0), f64::INFINITY).is_none());
    }

    #[test]
    fn line_hit_picks_nearer_side_and_filter_skips() {
        // Triangle 0 at z = +1, triangle 1 at z = −0.5 (same footprint).
        let p = [
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::new(1.0, 0.0, 1.0),
            DVec3::new(0.0, 1.0, 1.0),
            DVec3::new(0.0, 0.0, -0.5),
            DVec3::new(1.0, 0.0, -0.5),
            DVec3::new(0.0, 1.0, -0.5),
        ];
        let bvh = Bvh::new(&p, &[[0, 1, 2], [3, 5, 4]]);
        let o = DVec3::new(0.25, 0.25, 0.0);
        let h = bvh.line_hit(o, DVec3::Z, 10.0).unwrap();
        assert_eq!((h.triangle, h.t), (1, -0.5));
        assert!(close(h.point, DVec3::new(0.25, 0.25, -0.5)));
        let h = bvh.line_hit(o, -2.0 * DVec3::Z, 10.0).unwrap();
        assert_eq!((h.triangle, h.t), (1, 0.25));
        assert!(bvh.line_hit(o, DVec3::Z, 0.4).is_none());
        assert_eq!(bvh.line_hit(o, DVec3::Z, 0.5).unwrap().triangle, 1);
        // The ray only looks forward.
        assert_eq!(bvh.ray_hit(o, DVec3::Z, 0.0, 10.0).unwrap().triangle, 0);
        // The filter rejects triangle 1: the far side's hit is returned.
        let h = bvh.line_hit_filtered(o, DVec3::Z, 10.0, |f, _| f != 1).unwrap();
        assert_eq!((h.triangle, h.t), (0, 1.0));
        assert!(bvh.line_hit_filtered(o, DVec3::Z, 10.0, |_, t| t < -1.0).is_none());
        let hs = bvh.line_hits_filtered(&[o, o], &[DVec3::Z, DVec3::Z], 10.0, |q, f, _| q == 0 || f == 0);
        assert_eq!((hs[0].unwrap().triangle, hs[1].unwrap().triangle), (1, 0));
    }

    #[test]
    fn shared_edges_and_vertices_never_leak() {
        // A 4×4 grid of unit squares, two triangles each; rays through edges and vertices.
        let n = 4;
        let mut pos = Vec::new();
        for j in 0..=n {
            for i in 0..=n {
                pos.push(DVec3::new(i as f64, j as f64, 0.0));
            }
        }
        let mut tri = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let v = (j * (n + 1) + i) as u32;
                let w = n as u32 + 1;
                tri.push([v, v + 1, v + w + 1]);
                tri.push([v, v + w + 1, v + w]);
            }
        }
        let bvh = Bvh::new(&pos, &tri);
        for k in 0..=4 * n {
            for l in 0..=4 * n {
                let (x, y) = (k as f64 * 0.25, l as f64 * 0.25);
                let o = DVec3::new(x, y, 3.0);
                for d in [DVec3::new(0.0, 0.0, -1.0), DVec3::new(0.0, 0.0, -7.0)] {
                    let h = bvh.ray_hit(o, d, 0.0, f64::INFINITY).unwrap_or_else(|| panic!("leak at ({x}, {y})"));
                    assert!((h.t * d.length() - 3.0).abs() < 1e-12);
                }
                // Oblique rays aimed exactly at interior grid vertices and edge points (the
                // rounded direction may pass just outside a *border* edge, legitimately).
                if k == 0 || l == 0 || k == 4 * n || l == 4 * n {
                    continue;
                }
                let target = DVec3::new(x, y, 0.0);
                for o2 in [DVec3::new(0.37, 1.91, 2.3), DVec3::new(3.3, -0.7, -1.1)] {
                    assert!(bvh.ray_hit(o2, target - o2, 0.0, 2.0).is_some(), "leak at ({x}, {y}) from {o2}");
                    assert!(bvh.line_hit(o2, o2 - target, 2.0).is_some(), "leak at ({x}, {y}) from {o2}");
                }
            }
        }
    }

    #[test]
    fn lines_from_inside_a_closed_mesh_always_hit() {
        let (pos, tri) = crate::testing::icosphere(3);
        let bvh = Bvh::new(&pos, &tri);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..3000 {
            let o = DVec3::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
            // Aim at vertices (hits exactly on shared vertices) and at random directions.
            let d = if rng.random_bool(0.5) { pos[rng.random_range(0..pos.len())] - o } else { random_dir(&mut rng) };
            let h = bvh.line_hit(o, d, f64::INFINITY).expect("line leaked out of a closed mesh");
            let r = bvh.ray_hit(o, d, 0.0, f64::INFINITY).expect("ray leaked out of a closed mesh");
            assert!(h.t.abs() <= r.t);
        }
    }

    // ---- brute force agreement -------------------------------------------------------------

    fn random_dir(rng: &mut ChaCha8Rng) -> DVec3 {
        loop {
            let d = DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            if d.length_squared() > 1e-3 && d.length_squared() <= 1.0 {
                return d;
            }
        }
    }

    /// A random soup: mostly small triangles in the unit cube, some large, some degenerate.
    fn soup(rng: &mut ChaCha8Rng, n: usize) -> (Vec<DVec3>, Vec<[u32; 3]>) {
        let mut pos = Vec::new();
        let mut tri = Vec::new();
        for _ in 0..n {
            let c = DVec3::new(rng.random(), rng.random(), rng.random());
            let s = if rng.random_bool(0.05) { 0.8 } else { rng.random_range(0.01..0.15) };
            let a = c + s * random_dir(rng);
            let b = c + s * random_dir(rng);
            let d = match rng.random_range(0..20) {
                0 => a,                  // repeated corner
                1 => a + 0.37 * (b - a), // collinear
                _ => c + s * random_dir(rng),
            };
            let k = pos.len() as u32;
            pos.extend([a, b, d]);
            tri.push([k, k + 1, k + 2]);
        }
        // A few triangles sharing vertices (fans), for exact ties.
        let k = pos.len() as u32;
        pos.extend([DVec3::splat(0.5), DVec3::new(0.9, 0.5, 0.5), DVec3::new(0.5, 0.9, 0.5), DVec3::new(0.5, 0.5, 0.9)]);
        tri.extend([[k, k + 1, k + 2], [k, k + 2, k + 3], [k, k + 3, k + 1]]);
        (pos, tri)
    }

    fn brute_closest(pos: &[DVec3], tri: &[[u32; 3]], p: DVec3, max_d: f64) -> Option<ClosestPoint> {
        let mut best: Option<(f64, u32, DVec3, DVec3)> = None;
        for (f, t) in tri.iter().enumerate() {
            let (q, w) = closest_point_on_triangle(p, pos[t[0] as usize], pos[t[1] as usize], pos[t[2] as usize]);
            let d2 = (p - q).length_squared();
            if d2 <= max_d * max_d && best.is_none_or(|b| d2 < b.0) {
                best = Some((d2, f as u32, q, w));
            }
        }
        best.map(|(d2, f, q, w)| ClosestPoint { point: q, triangle: f, barycentric: w, distance: d2.sqrt() })
    }

    fn brute_cast(pos: &[DVec3], tri: &[[u32; 3]], o: DVec3, d: DVec3, lo: f64, hi: f64, line: bool) -> Option<RayHit> {
        let pre = RayPre::new(o, d);
        let mut best: Option<(f64, RayHit)> = None;
        for (f, t) in tri.iter().enumerate() {
            let c = [pos[t[0] as usize], pos[t[1] as usize], pos[t[2] as usize]];
            if let Some((t, u, v, w, inv)) = pre.triangle(&c) {
                let key = if line { t.abs() } else { t };
                if t >= lo && t <= hi && best.is_none_or(|b| key < b.0) {
                    let bary = DVec3::new(u * inv, v * inv, w * inv);
                    let point = c[0] * bary.x + c[1] * bary.y + c[2] * bary.z;
                    best = Some((key, RayHit { t, point, triangle: f as u32, barycentric: bary }));
                }
            }
        }
        best.map(|b| b.1)
    }

    /// Möller–Trumbore, as an independent reference for the watertight test.
    fn moller_trumbore(o: DVec3, d: DVec3, [a, b, c]: [DVec3; 3]) -> Option<f64> {
        let e1 = b - a;
        let e2 = c - a;
        let pv = d.cross(e2);
        let det = e1.dot(pv);
        if det.abs() < 1e-300 {
            return None;
        }
        let tv = o - a;
        let u = tv.dot(pv) / det;
        let qv = tv.cross(e1);
        let v = d.dot(qv) / det;
        (u >= 0.0 && v >= 0.0 && u + v <= 1.0).then(|| e2.dot(qv) / det)
    }

    #[test]
    fn triangle_primitives_match_independent_references() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20000 {
            let [a, b, c] = [random_dir(&mut rng), random_dir(&mut rng), random_dir(&mut rng)];
            let p = 2.0 * random_dir(&mut rng);
            // Closest point: projection if inside, else the nearest edge point.
            let (q, w) = closest_point_on_triangle(p, a, b, c);
            let n = (b - a).cross(c - a);
            let proj = p - n * ((p - a).dot(n) / n.length_squared());
            let area = |x: DVec3, y: DVec3, z: DVec3| (y - x).cross(z - x).dot(n);
            let bw = DVec3::new(area(proj, b, c), area(a, proj, c), area(a, b, proj)) / n.length_squared();
            let reference = if bw.min_element() >= 0.0 {
                proj
            } else {
                [closest_on_segment(p, a, b).0, closest_on_segment(p, b, c).0, closest_on_segment(p, c, a).0]
                    .into_iter()
                    .min_by(|x, y| (p - *x).length_squared().total_cmp(&(p - *y).length_squared()))
                    .unwrap()
            };
            assert!(((p - q).length() - (p - reference).length()).abs() < 1e-9, "{p} {a} {b} {c}");
            assert!(close(w.x * a + w.y * b + w.z * c, q) && w.min_element() >= 0.0 && (w.element_sum() - 1.0).abs() < 1e-12);
            // Ray test against Möller–Trumbore (random rays essentially never graze an edge).
            let o = 2.0 * random_dir(&mut rng);
            let d = random_dir(&mut rng) * rng.random_range(0.1..10.0);
            let ours = RayPre::new(o, d).triangle(&[a, b, c]).map(|h| h.0);
            let mt = moller_trumbore(o, d, [a, b, c]);
            assert_eq!(ours.is_some(), mt.is_some(), "{o} {d}");
            if let (Some(x), Some(y)) = (ours, mt) {
                assert!((x - y).abs() <= 1e-9 * (1.0 + y.abs()), "{x} {y}");
            }
        }
    }

    #[test]
    fn closest_point_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        for case in 0..8 {
            let n = [200, 2000, 700, 1500, 300, 1000, 250, 1800][case];
            let (pos, tri) = soup(&mut rng, n);
            let bvh = Bvh::new(&pos, &tri);
            assert_eq!(bvh.len(), tri.len());
            let mut queries = Vec::new();
            for _ in 0..400 {
                let p = if rng.random_bool(0.2) {
                    pos[rng.random_range(0..pos.len())] // exactly on a vertex: ties
                } else {
                    DVec3::new(rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5))
                };
                let max_d = if rng.random_bool(0.5) { f64::INFINITY } else { rng.random_range(0.0..0.2) };
                let got = bvh.closest_point(p, max_d);
                let want = brute_closest(&pos, &tri, p, max_d);
                assert_eq!(got.is_some(), want.is_some(), "case {case}: {p} {max_d}");
                if let (Some(g), Some(w)) = (got, want) {
                    assert!((g.distance - w.distance).abs() <= 1e-9 * w.distance.max(1e-300), "{g:?} {w:?}");
                    assert_eq!(g, w, "not bit-identical to brute force");
                    let t = tri[g.triangle as usize];
                    let on = g.barycentric.x * pos[t[0] as usize] + g.barycentric.y * pos[t[1] as usize] + g.barycentric.z * pos[t[2] as usize];
                    assert!(close(on, g.point) && g.barycentric.min_element() >= 0.0, "{g:?}");
                    assert!((g.barycentric.element_sum() - 1.0).abs() < 1e-12);
                    assert!(((g.point - p).length() - g.distance).abs() <= 1e-12);
                }
                queries.push((p, max_d));
            }
            // Batch equals single queries.
            let ps: Vec<DVec3> = queries.iter().map(|q| q.0).collect();
            let batch = bvh.closest_points(&ps, 0.1);
            for (p, b) in ps.iter().zip(&batch) {
                assert_eq!(*b, bvh.closest_point(*p, 0.1));
            }
        }
    }

    fn random_ray(rng: &mut ChaCha8Rng) -> (DVec3, DVec3) {
        let o = DVec3::new(rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5));
        let mut d = random_dir(rng) * rng.random_range(0.05..20.0);
        match rng.random_range(0..10) {
            0 => d.x = 0.0, // axis-parallel components: infinite inverse
            1 => {
                d.y = 0.0;
                d.z = 0.0;
            }
            _ => {}
        }
        if d == DVec3::ZERO {
            d = DVec3::Z;
        }
        (o, d)
    }

    #[test]
    fn ray_and_line_hits_agree_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..8 {
            let n = [2000, 200, 1200, 500, 1600, 900, 350, 1100][case];
            let (pos, tri) = soup(&mut rng, n);
            let bvh = Bvh::new(&pos, &tri);
            let mut os = Vec::new();
            let mut ds = Vec::new();
            let mut hits = 0;
            for _ in 0..500 {
                let (o, d) = random_ray(&mut rng);
                let (lo, hi) = match rng.random_range(0..3) {
                    0 => (0.0, f64::INFINITY),
                    1 => (rng.random_range(-0.1..0.1), rng.random_range(0.0..1.0) / d.length()),
                    _ => (f64::NEG_INFINITY, f64::INFINITY),
                };
                let got = bvh.ray_hit(o, d, lo, hi);
                let want = brute_cast(&pos, &tri, o, d, lo, hi, false);
                assert_eq!(got.is_some(), want.is_some(), "ray case {case}: {o} {d} [{lo}, {hi}]");
                if let (Some(g), Some(w)) = (got, want) {
                    assert!((g.t - w.t).abs() <= 1e-9 * (1.0 + w.t.abs()));
                    assert_eq!(g, w);
                    hits += 1;
                }
                let max_t = if rng.random_bool(0.5) { f64::INFINITY } else { rng.random_range(0.0..0.5) / d.length() };
                // Both ways in one traversal: bit-identical to the two rays.
                let (fw, bw) = bvh.ray_hit_both_ways(o, d, max_t);
                assert_eq!(fw, bvh.ray_hit(o, d, 0.0, max_t), "forward, case {case}: {o} {d} {max_t}");
                assert_eq!(bw, bvh.ray_hit(o, -d, 0.0, max_t), "backward, case {case}: {o} {d} {max_t}");
                assert_eq!(bw, brute_cast(&pos, &tri, o, -d, 0.0, max_t, false));
                let got = bvh.line_hit(o, d, max_t);
                let want = brute_cast(&pos, &tri, o, d, -max_t, max_t, true);
                assert_eq!(got.is_some(), want.is_some(), "line case {case}: {o} {d} {max_t}");
                if let (Some(g), Some(w)) = (got, want) {
                    assert!((g.t - w.t).abs() <= 1e-9 * (1.0 + w.t.abs()));
                    assert_eq!(g, w);
                    let t = tri[g.triangle as usize];
                    let on = g.barycentric.x * pos[t[0] as usize] + g.barycentric.y * pos[t[1] as usize] + g.barycentric.z * pos[t[2] as usize];
                    assert!(close(on, g.point) && (g.point - (o + g.t * d)).length() < 1e-9);
                }
                os.push(o);
                ds.push(d);
            }
            assert!(hits > 50, "too few hits to be a test: {hits}");
            let batch = bvh.line_hits(&os, &ds, 0.3);
            for i in 0..os.len() {
                assert_eq!(batch[i], bvh.line_hit(os[i], ds[i], 0.3));
            }
        }
    }

    #[test]
    fn results_identical_on_one_and_two_threads() {
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        // Large enough for the parallel build to kick in.
        let (pos, tri) = soup(&mut rng, 20000);
        let ps: Vec<DVec3> = (0..5000).map(|_| DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let ds: Vec<DVec3> = (0..5000).map(|_| random_dir(&mut rng)).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let bvh = Bvh::new(&pos, &tri);
                let cp = bvh.closest_points(&ps, f64::INFINITY);
                let lh = bvh.line_hits(&ps, &ds, f64::INFINITY);
                (bvh.pairs, bvh.ids, cp, lh)
            })
        };
        let one = run(1);
        let two = run(2);
        assert!(one == two, "results depend on the thread count");
        // Large batches run in Morton order internally: still the single-query answers, in order.
        assert!(ps.len() >= BATCH_SORT_MIN);
        let bvh = Bvh::new(&pos, &tri);
        for i in 0..ps.len() {
            assert_eq!(one.2[i], bvh.closest_point(ps[i], f64::INFINITY));
            assert_eq!(one.3[i], bvh.line_hit(ps[i], ds[i], f64::INFINITY));
        }
        let rays = bvh.ray_hits(&ps, &ds, 0.0, f64::INFINITY);
        let both = bvh.ray_hits_both_ways(&ps, &ds, f64::INFINITY);
        for i in 0..ps.len() {
            assert_eq!(rays[i], bvh.ray_hit(ps[i], ds[i], 0.0, f64::INFINITY));
            assert_eq!(both[i], (rays[i], bvh.ray_hit(ps[i], -ds[i], 0.0, f64::INFINITY)));
        }
        let filt = bvh.line_hits_filtered(&ps, &ds, f64::INFINITY, |q, f, _| (q as u32 ^ f) & 1 == 0);
        for i in 0..ps.len() {
            assert_eq!(filt[i], bvh.line_hit_filtered(ps[i], ds[i], f64::INFINITY, |f, _| (i as u32 ^ f) & 1 == 0));
        }
    }

    #[test]
    fn pathological_inputs_build_shallow_trees() {
        // Many triangles with the same centroid, and a long thin strip.
        let mut pos = Vec::new();
        let mut tri = Vec::new();
        for i in 0..3000u32 {
            let s = 1.0 + i as f64 * 1e-3;
            pos.extend([DVec3::new(-s, 0.0, 0.0), DVec3::new(s, 0.0, s * 0.1), DVec3::new(0.0, 0.0, -s * 0.1)]);
            tri.push([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        for i in 0..45u32 {
            let x = 1000f64.powi(i as i32); // exponentially spread: SAH peels one at a time
            let k = pos.len() as u32;
            pos.extend([DVec3::new(x, 1.0, 0.0), DVec3::new(x + 1.0, 1.0, 0.0), DVec3::new(x, 2.0, 0.0)]);
            tri.push([k, k + 1, k + 2]);
        }
        let bvh = Bvh::new(&pos, &tri);
        fn depth(bvh: &Bvh, i: u32) -> usize {
            let n = bvh.node(i);
            if n.count > 0 { 0 } else { 1 + depth(bvh, 2 * n.index).max(depth(bvh, 2 * n.index + 1)) }
        }
        let d = depth(&bvh, 0);
        assert!(d > SAH_MAX_DEPTH && d < STACK, "depth {d}: the median fallback is not exercised");
        let p = DVec3::new(0.5, 0.3, 0.0);
        assert_eq!(bvh.closest_point(p, f64::INFINITY), brute_closest(&pos, &tri, p, f64::INFINITY));
        for x in [1000f64.powi(2) + 0.2, 1000f64.powi(4) + 0.2] {
            let o = DVec3::new(x, 1.1, 1.0);
            let h = bvh.ray_hit(o, -DVec3::Z, 0.0, 5.0);
            assert_eq!(h, brute_cast(&pos, &tri, o, -DVec3::Z, 0.0, 5.0, false));
            assert!(h.is_some());
        }
    }
}
