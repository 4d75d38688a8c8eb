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
//! - **Tree**: the binary SAH tree is collapsed into an 8-wide one (each node's children are
//!   the largest-area inner build nodes opened until there are eight), so a cast visits about
//!   a third as many nodes, and each visit tests eight boxes in one pass over eight lanes.
//! - **Traversal**: depth-first, nearest child first, a fixed stack of deferred children with
//!   their parameter interval (rays: entry `t`; lines: `|t|` of the end nearest the origin);
//!   a deferred child is skipped when it no longer meets the shrinking interval of the best
//!   hit(s). The hit children's nodes and leaves are prefetched when they are found.
//!   Ray–box: the slab test in `f32`, with per-ray constants that fold in a bound on its own
//!   rounding (see [`RayPre::slabs`]), so that its interval always contains the exact one;
//!   rays with a zero (or extreme) direction component use the `f64` slab test widened by a
//!   relative `1e-15` (Ize, *Robust BVH ray traversal*, JCGT 2013). Leaves: an 8-lane `f32`
//!   prefilter of the watertight test with an error margin ([`RayPre::candidates`]) drops the
//!   triangles the line certainly misses (on a scan, all but ~1.5 of ~10 tested per cast);
//!   the rest get the exact `f64` test.
//! - **Batches** ([`Bvh::closest_points`], [`Bvh::line_hits`], …) of 2048 queries or more run in
//!   Morton order of their query points (sorted internally, results written back to their
//!   input positions), so that consecutive queries on a thread share cached nodes and
//!   triangles: 2–3× faster for incoherent input. Queries are read 128 at a time before their
//!   work starts, and batch casts interleave eight traversals per thread, one node or leaf of
//!   each in turn, so that one cast's wait for memory overlaps the others' work. On x86-64
//!   with AVX2 the batch casts run in an AVX2 build of the same code (8-lane box and
//!   prefilter tests in one instruction each); the results are the same without it.
//!
//! # Layout and precision
//!
//! Nodes are 256 bytes, 64-byte aligned: eight child boxes in `f32`, side by side per axis
//! (rounded outward, then one more `f32` ulp outward, plus an absolute pad of `2⁻³³ ×` the
//! largest coordinate magnitude), each child's index and count. A leaf (≤ 8 triangles) has a
//! 320-byte packet with its corners in `f32`, side by side, for the prefilter. Triangle corners
//! are copied in leaf order, contiguously, as `f64` (72 bytes per triangle, plus a 4-byte input
//! index): about 167 bytes per triangle in all on a scan. Every result (points, distances, `t`,
//! barycentrics) is computed in `f64` from the original coordinates; the `f32` boxes and
//! packets only decide which triangles to test, and since both tests are conservative (the
//! boxes strictly contain the `f64` triangles, the slab intervals contain the exact ones, the
//! prefilter drops a triangle only when the exact test would) they never wrongly prune one.
//! Why pruning is exact for closest points: the computed closest point lies in the triangle's
//! corner box ⊆ the node box, and IEEE rounding is monotone, so the computed box distance (in
//! `f64` from the `f32` box) is never larger than the computed triangle distance. For rays the
//! pad absorbs the rounding of the triangle test for origins within about 10⁵ scene sizes of
//! the mesh.
//!
//! Indices: `triangle` in every result is the index into the `triangles` slice given to
//! [`Bvh::new`]; barycentrics `(w0, w1, w2)` refer to its corners `a, b, c` and sum to 1 (up to
//! rounding): `point = w0·a + w1·b + w2·c`.

// `!(x > 0.0)` and friends are deliberate: they are also true for NaN, which must be rejected.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Lane loops index several arrays in step (the shape that vectorises).
#![allow(clippy::needless_range_loop)]

use std::mem::MaybeUninit;

use glam::DVec3;
use rayon::prelude::*;

use crate::mesh::{Aabb, Mesh};

/// Most triangles in a leaf.
pub const MAX_LEAF: usize = 8;
/// SAH bins per axis.
const BINS: usize = 16;
/// Depth from which the build uses median splits (bounds the depth to ≤ 62).
const SAH_MAX_DEPTH: usize = 32;
/// Children per node.
const WIDTH: usize = 8;
/// `count` of an unused child slot.
const EMPTY: u32 = u32::MAX;
/// Deepest tree the traversal stack allows (the tree is no deeper than the binary build tree, ≤ 62).
const MAX_DEPTH: usize = 64;
/// Traversal stack entries (deferred children): each node visit defers at most `WIDTH − 1`.
const STACK: usize = (WIDTH - 1) * MAX_DEPTH + 1;
/// Unit roundoff of `f32`.
const U32: f64 = 1.0 / 16_777_216.0;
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

/// An 8-wide node: the boxes of up to eight children side by side, per axis (`lo[axis][k]`,
/// `hi[axis][k]`, `f32` rounded outward), so that one pass over eight lanes tests them all.
/// Child `k` is an inner node (`count[k] == 0`: node `index[k]`), a leaf (triangles from slot
/// `index[k]` in leaf order; `count[k] = packet << 4 | triangles`) or unused (`count[k] == EMPTY`, box inverted: it never hits).
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(64))]
struct Node {
    lo: [[f32; WIDTH]; 3],
    hi: [[f32; WIDTH]; 3],
    index: [u32; WIDTH],
    count: [u32; WIDTH],
}

const _: () = assert!(std::mem::size_of::<Node>() == 256);

impl Node {
    const UNUSED: Node = Node { lo: [[f32::INFINITY; WIDTH]; 3], hi: [[f32::NEG_INFINITY; WIDTH]; 3], index: [0; WIDTH], count: [EMPTY; WIDTH] };

    #[inline(always)]
    fn child(&self, k: usize) -> Child {
        Child { index: self.index[k], count: self.count[k] }
    }
}

/// The corners of one leaf's triangles in `f32` (rounded to nearest), side by side
/// (`v[corner][axis][lane]`), for the ray casts' prefilter ([`RayPre::candidates`]). Unused
/// lanes are zero.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(64))]
struct Packet {
    v: [[[f32; WIDTH]; 3]; 3],
}

impl Packet {
    fn new(tris: &[[DVec3; 3]]) -> Packet {
        let mut p = Packet { v: [[[0.0; WIDTH]; 3]; 3] };
        for (l, tri) in tris.iter().enumerate() {
            for (c, v) in tri.iter().enumerate() {
                for a in 0..3 {
                    p.v[c][a][l] = v[a] as f32;
                }
            }
        }
        p
    }
}

const _: () = assert!(MAX_LEAF <= WIDTH && MAX_LEAF < 16 && std::mem::size_of::<Packet>() == 320);

/// A child reference, as in [`Node`]: inner node `index` (`count == 0`) or a leaf (triangles
/// from slot `index`, `count = packet << 4 | triangles`).
#[derive(Debug, Clone, Copy)]
struct Child {
    index: u32,
    count: u32,
}

impl Child {
    const ROOT: Child = Child { index: 0, count: 0 };

    /// A leaf's encoded `count` (`triangles` in 1..=8, fits since `MAX_LEAF < 16`).
    fn leaf_count(packet: usize, triangles: usize) -> u32 {
        assert!(packet < 1 << 28, "Bvh::new: too many leaves");
        ((packet as u32) << 4) | triangles as u32
    }

    #[inline(always)]
    fn is_leaf(self) -> bool {
        self.count != 0
    }

    /// A leaf's triangle slots.
    #[inline(always)]
    fn slots(self) -> std::ops::Range<usize> {
        self.index as usize..self.index as usize + (self.count & 15) as usize
    }

    /// A leaf's packet.
    #[inline(always)]
    fn packet(self) -> usize {
        (self.count >> 4) as usize
    }
}

/// BVH over a triangle soup; owns a copy of the corners, in leaf order. See the module docs.
#[derive(Clone)]
pub struct Bvh {
    /// 8-wide nodes; the root is node 0.
    nodes: Vec<Node>,
    /// Per axis, an upper bound on `|coordinate|` over every node box (for the `f32` slab test).
    coord_max: [f64; 3],
    /// One packet per leaf (a leaf child's `index`).
    packets: Vec<Packet>,
    /// Triangle corners in leaf order.
    tris: Vec<[DVec3; 3]>,
    /// Input index of each triangle in leaf order.
    ids: Vec<u32>,
    /// Exact (`f64`) bounds of the indexed triangles.
    bounds: Aabb,
}

impl std::fmt::Debug for Bvh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bvh").field("triangles", &self.tris.len()).field("nodes", &self.nodes.len()).field("bounds", &self.bounds).finish()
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

impl BNode {
    fn bounds(&self) -> (DVec3, DVec3) {
        match self {
            BNode::Leaf { lo, hi, .. } | BNode::Inner { lo, hi, .. } => (*lo, *hi),
        }
    }
}

/// Writes the node of `kids` (subtrees of the build tree) at `slot` and its descendants after
/// it, depth-first; returns the depth below `slot`. The inner build node of largest surface
/// area among the kids is opened into its two children until there are [`WIDTH`] kids or only
/// leaves (the usual collapse of a binary SAH tree into a wide one). `tris`: the corners in
/// leaf order, for the leaves' packets.
fn flatten(mut kids: Vec<&BNode>, slot: usize, nodes: &mut Vec<Node>, packets: &mut Vec<Packet>, tris: &[[DVec3; 3]], pad: f64) -> usize {
    while kids.len() < WIDTH {
        let open = kids
            .iter()
            .enumerate()
            .filter_map(|(i, k)| match k {
                BNode::Inner { lo, hi, kids: grand } => Some((i, half_area(*lo, *hi), grand)),
                BNode::Leaf { .. } => None,
            })
            .max_by(|(i, a, _), (j, b, _)| a.total_cmp(b).then(j.cmp(i)));
        let Some((i, _, grand)) = open else { break };
        kids.splice(i..=i, [&grand[0], &grand[1]]);
    }
    let mut node = Node::UNUSED;
    let mut depth = 0;
    for (k, kid) in kids.iter().enumerate() {
        let (lo, hi) = kid.bounds();
        let (lo, hi) = (lo - DVec3::splat(pad), hi + DVec3::splat(pad));
        for a in 0..3 {
            node.lo[a][k] = f32_down(lo[a]);
            node.hi[a][k] = f32_up(hi[a]);
        }
        match kid {
            BNode::Leaf { start, count, .. } => {
                node.index[k] = *start as u32;
                node.count[k] = Child::leaf_count(packets.len(), *count);
                packets.push(Packet::new(&tris[*start..*start + *count]));
            }
            BNode::Inner { kids: grand, .. } => {
                let c = nodes.len();
                nodes.push(Node::UNUSED);
                node.index[k] = c as u32;
                node.count[k] = 0;
                depth = depth.max(1 + flatten(vec![&grand[0], &grand[1]], c, nodes, packets, tris, pad));
            }
        }
    }
    nodes[slot] = node;
    depth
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

/// A ray prepared for the watertight test and the slab tests.
#[derive(Clone, Copy)]
struct RayPre {
    org: DVec3,
    /// Origin and inverse direction per axis, for the `f64` slab test.
    o: [f64; 3],
    inv: [f64; 3],
    /// Per axis: whether the ray enters that slab through the box's max side (`dir < 0`).
    near_hi: [bool; 3],
    /// The `f32` slab test applies (see [`RayPre::slabs`]); else the `f64` one does.
    fast: bool,
    /// `f32` slab test, per axis: `t = plane · inv32 − c`, with `c = cn` for the entry plane and
    /// `c = cf` for the exit plane.
    inv32: [f32; 3],
    cn: [f32; 3],
    cf: [f32; 3],
    /// Triangle prefilter ([`RayPre::candidates`]): origin and shear in `f32`, and the bound
    /// `e` on the error of the sheared `f32` coordinates.
    o32: [f32; 3],
    sx32: f32,
    sy32: f32,
    e32: f32,
    kx: usize,
    ky: usize,
    kz: usize,
    sx: f64,
    sy: f64,
    sz: f64,
}

impl RayPre {
    /// `coord_max`: per axis, a bound on `|coordinate|` of every box the ray will be tested on.
    fn new(org: DVec3, dir: DVec3, coord_max: [f64; 3]) -> RayPre {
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
        let o = org.to_array();
        // The f32 test's constants (see `slabs` for the error bound); only for directions with
        // no zero component and constants that stay far from f32 overflow.
        let mut fast = true;
        let (mut inv32, mut cn, mut cf) = ([0f32; 3], [0f32; 3], [0f32; 3]);
        for k in 0..3 {
            let oi = o[k] * inv[k];
            // (+1e-30: products and constants far below f32's normal range round absolutely.)
            let e = 4.0 * U32 * (coord_max[k] + o[k].abs()) * inv[k].abs() + 1e-30;
            let limit = 1e36;
            fast &= inv[k].abs() > 1e-30 && inv[k].abs() * (coord_max[k] + 1.0) < limit && oi.abs() + e < limit;
            inv32[k] = inv[k] as f32;
            cn[k] = (oi + e) as f32;
            cf[k] = (oi - e) as f32;
        }
        // |v|, |o|, |v − o| ≤ m on every axis for every corner.
        let m = (0..3).map(|k| coord_max[k] + o[k].abs()).fold(0.0, f64::max);
        let sx = dir[kx] / dir[kz];
        let sy = dir[ky] / dir[kz];
        RayPre {
            org,
            o,
            inv,
            o32: o.map(|v| v as f32),
            sx32: sx as f32,
            sy32: sy as f32,
            e32: f32_up(10.0 * U32 * m),
            // Sign bit, not `< 0`: a −0 component has inverse −∞ and enters through the max side.
            near_hi: inv.map(|v| v.is_sign_negative()),
            fast,
            inv32,
            cn,
            cf,
            kx,
            ky,
            kz,
            sx,
            sy,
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

    /// The lanes of a leaf's packet whose triangle the exact test ([`RayPre::triangle`]) may
    /// hit: a superset of them, as a bit mask. A lane is left out only when, in `f32`, one edge
    /// function is certainly negative and another certainly positive (the line passes outside
    /// the triangle), which the exact test rejects too.
    ///
    /// Error bound: with `m` bounding `|v|`, `|o|` and `|v − o|` per axis and `u = 2⁻²⁴`, each
    /// sheared `f32` coordinate `X̃ = fl(fl(ṽx − õx) − s̃x·fl(ṽz − õz))` is within `8.1u·m` of
    /// the exact one (`|sx|, |sy| ≤ 1`); `e = 10u·m`. An edge function `Xb·Yc − Yb·Xc` is then
    /// within `4eR + 2e² + 4.02u·R²` of the exact one, `R` the largest `|X̃|, |Ỹ|` of the
    /// triangle; that times 1.25 (which also covers the `f64` test's own rounding, ~10⁻⁹ of it)
    /// is the margin `E`. NaN or ∞ anywhere keeps the lane.
    #[inline(always)]
    fn candidates(&self, p: &Packet, count: usize) -> u32 {
        let (kx, ky, kz) = (self.kx, self.ky, self.kz);
        let (ox, oy, oz) = (self.o32[kx], self.o32[ky], self.o32[kz]);
        let (sx, sy, e) = (self.sx32, self.sy32, self.e32);
        let mut xs = [[0f32; WIDTH]; 3];
        let mut ys = [[0f32; WIDTH]; 3];
        for c in 0..3 {
            for l in 0..WIDTH {
                let dz = p.v[c][kz][l] - oz;
                xs[c][l] = (p.v[c][kx][l] - ox) - sx * dz;
                ys[c][l] = (p.v[c][ky][l] - oy) - sy * dz;
            }
        }
        let mut mask = 0u32;
        for l in 0..WIDTH {
            let (ax, ay, bx, by, cx, cy) = (xs[0][l], ys[0][l], xs[1][l], ys[1][l], xs[2][l], ys[2][l]);
            let r = ax.abs().max(ay.abs()).max(bx.abs()).max(by.abs()).max(cx.abs()).max(cy.abs());
            let big = 1.25 * (r * (4.0 * e + 4.02 * U32 as f32 * r) + 2.0 * e * e);
            let u = cx * by - cy * bx;
            let v = ax * cy - ay * cx;
            let w = bx * ay - by * ax;
            let neg = u < -big || v < -big || w < -big;
            let pos = u > big || v > big || w > big;
            mask |= (!(neg && pos) as u32) << l;
        }
        mask & ((1u32 << count) - 1)
    }

    /// Parameter intervals `[a, b]` of the line inside each child box of `n`, intersected with
    /// `[lower, upper]`; `a > b` when it misses (always for unused slots). Conservative: the
    /// interval contains the exact (real-number) one of the ray and the box.
    ///
    /// `f32` test (`fast`): `t = plane · inv32 − c` per axis, where the constants `c` of the entry
    /// and exit planes are `o/d ± E` with `E = 4u (coord_max + |o|) / |d|`, `u = 2⁻²⁴`. The
    /// computed `t` differs from `(plane − o)/d` by at most `3.1u (|plane/d| + |o/d|) < E` (the
    /// `f32` rounding of `1/d`, of the product, of the constant and of the difference), so the
    /// entry `t` is never above the exact one and the exit `t` never below.
    /// `f64` test (a zero direction component, or constants near `f32` overflow): the slab test
    /// in `f64`, widened (Ize 2013), then rounded outward to `f32`. An axis whose slab test is
    /// 0·∞ (origin on a slab plane of a ray parallel to it) gives NaN and is ignored: the
    /// compare-selects keep the running value.
    #[inline(always)]
    fn slabs(&self, n: &Node, lower: f32, upper: f32) -> ([f32; WIDTH], [f32; WIDTH]) {
        let mut near = [lower; WIDTH];
        let mut far = [upper; WIDTH];
        if self.fast {
            for k in 0..3 {
                let (pn, pf) = if self.near_hi[k] { (&n.hi[k], &n.lo[k]) } else { (&n.lo[k], &n.hi[k]) };
                let (inv, cn, cf) = (self.inv32[k], self.cn[k], self.cf[k]);
                for l in 0..WIDTH {
                    let t0 = pn[l] * inv - cn;
                    let t1 = pf[l] * inv - cf;
                    near[l] = if t0 > near[l] { t0 } else { near[l] };
                    far[l] = if t1 < far[l] { t1 } else { far[l] };
                }
            }
            return (near, far);
        }
        for l in 0..WIDTH {
            let (mut a, mut b) = (lower as f64, upper as f64);
            for k in 0..3 {
                let (pn, pf) = if self.near_hi[k] { (n.hi[k][l], n.lo[k][l]) } else { (n.lo[k][l], n.hi[k][l]) };
                let t0 = (pn as f64 - self.o[k]) * self.inv[k];
                let t1 = (pf as f64 - self.o[k]) * self.inv[k];
                a = if t0 > a { t0 } else { a };
                b = if t1 < b { t1 } else { b };
            }
            near[l] = f32_down(a - a.abs() * SLAB_WIDEN);
            far[l] = f32_up(b + b.abs() * SLAB_WIDEN);
        }
        (near, far)
    }
}

/// A triangle hit during a cast: leaf slot, `t`, the unnormalised barycentrics `U, V, W` and
/// `1/(U+V+W)` of [`RayPre::triangle`].
type Candidate = (usize, f64, f64, f64, f64, f64);

/// Squared distance from `p` to each child box of `n` (0 inside; +∞ for unused slots).
#[inline(always)]
fn box_dist2(n: &Node, p: [f64; 3]) -> [f64; WIDTH] {
    let mut d2 = [0.0; WIDTH];
    for k in 0..3 {
        for l in 0..WIDTH {
            let a = n.lo[k][l] as f64 - p[k];
            let b = p[k] - n.hi[k][l] as f64;
            let d = if a > b { a } else { b };
            let d = if d > 0.0 { d } else { 0.0 };
            d2[l] += d * d;
        }
    }
    d2
}

/// Asks for the cache lines of `bytes` bytes from `p` (a hint: no effect on results; a no-op
/// off x86-64).
#[inline(always)]
fn prefetch<T>(p: *const T, bytes: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        let p = p as *const i8;
        for off in (0..bytes).step_by(64) {
            // SAFETY: a prefetch never faults, whatever the address.
            #[allow(unused_unsafe)]
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(off))
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, bytes);
}

/// The lanes of `mask` sorted by ascending `key` (ties: lower lane first), and how many.
#[inline(always)]
fn sorted_lanes<T: PartialOrd + Copy>(mask: u32, key: &[T; WIDTH]) -> ([usize; WIDTH], usize) {
    let mut lanes = [0usize; WIDTH];
    let mut m = 0;
    let mut bits = mask;
    while bits != 0 {
        let l = bits.trailing_zeros() as usize;
        bits &= bits - 1;
        let mut j = m;
        while j > 0 && key[lanes[j - 1]] > key[l] {
            lanes[j] = lanes[j - 1];
            j -= 1;
        }
        lanes[j] = l;
        m += 1;
    }
    (lanes, m)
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

/// Queries gathered at a time by [`run_in_order`].
const GATHER: usize = 128;

/// Runs `f(i, gather(i))` for every `i` of `order` (a permutation of `0..n`) in parallel, in
/// that order, and returns the results by index `i` (see [`run_blocks`]).
pub(crate) fn run_in_order<Q: Copy + Send, T: Send + Sync + Copy>(
    order: &[u32],
    gather: impl Fn(usize) -> Q + Sync,
    f: impl Fn(usize, Q) -> Option<T> + Sync,
) -> Vec<Option<T>> {
    run_blocks(order, gather, |qs, rs| {
        for (r, &(i, q)) in rs.iter_mut().zip(qs) {
            *r = f(i, q);
        }
    })
}

/// Runs the queries `i` of `order` (a permutation of `0..n`) in parallel, in that order, in
/// blocks of [`GATHER`]: `gather(i)` reads a query's inputs, for a whole block before any of
/// its work (so that the scattered reads overlap instead of each stalling its query), then
/// `block(queries, results)` gets the block's `(i, inputs)` and fills their results (given
/// `R::default()`, e.g. `None`), which go straight to their place `i` of the output. Panics if
/// `order` is not a permutation.
pub(crate) fn run_blocks<Q: Copy + Send, R: Copy + Default + Send + Sync>(
    order: &[u32],
    gather: impl Fn(usize) -> Q + Sync,
    block: impl Fn(&[(usize, Q)], &mut [R]) + Sync,
) -> Vec<R> {
    let n = order.len();
    let mut seen = vec![false; n];
    for &i in order {
        assert!((i as usize) < n && !std::mem::replace(&mut seen[i as usize], true), "run_blocks: order is not a permutation");
    }
    drop(seen);
    let mut out: Vec<R> = vec![R::default(); n];
    let dst = SharedOut(out.as_mut_ptr());
    order.par_chunks(GATHER).for_each_init(
        || (Vec::with_capacity(GATHER), Vec::with_capacity(GATHER)),
        |(qs, rs): &mut (Vec<(usize, Q)>, Vec<R>), b| {
            qs.clear();
            qs.extend(b.iter().map(|&i| (i as usize, gather(i as usize))));
            rs.clear();
            rs.resize(qs.len(), R::default());
            block(qs, rs);
            for (&(i, _), &r) in qs.iter().zip(rs.iter()) {
                // SAFETY: `i < n`, and `order` is a permutation, so no other block writes `i`;
                // `out` outlives the loop and is not read during it; `R: Copy` needs no drop.
                unsafe { dst.at(i).write(r) };
            }
        },
    );
    out
}

/// The output of [`run_blocks`], written at disjoint indices from several threads.
struct SharedOut<T>(*mut T);

// SAFETY: only used by `run_blocks`, whose writes go to distinct elements.
unsafe impl<T: Send> Send for SharedOut<T> {}
unsafe impl<T: Send> Sync for SharedOut<T> {}

impl<T> SharedOut<T> {
    /// Element `i` (a method, so that closures capture the whole wrapper, not its pointer).
    fn at(&self, i: usize) -> *mut T {
        self.0.wrapping_add(i)
    }
}

/// [`run_blocks`] for queries `0..n`. With `points` (one per query) and a large batch, the
/// queries run in Morton order of their points within `bounds`, so that consecutive queries
/// on a thread touch the same nodes and triangles (2–3× faster for incoherent input); each
/// result is unchanged by the order.
pub(crate) fn run_batch<Q: Copy + Send, R: Copy + Default + Send + Sync>(
    n: usize,
    points: impl Fn(usize) -> DVec3 + Sync,
    bounds: Aabb,
    gather: impl Fn(usize) -> Q + Sync,
    block: impl Fn(&[(usize, Q)], &mut [R]) + Sync,
) -> Vec<R> {
    assert!(n < u32::MAX as usize, "run_batch: too many queries");
    let order = if n < BATCH_SORT_MIN { (0..n as u32).collect() } else { morton_order(n, points, bounds) };
    run_blocks(&order, gather, block)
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
            return Bvh { nodes: Vec::new(), coord_max: [0.0; 3], packets: Vec::new(), tris: Vec::new(), ids: Vec::new(), bounds: Aabb::EMPTY };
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
        let tris: Vec<[DVec3; 3]> = idx.iter().map(|&k| corners[k as usize]).collect();
        let ids = idx.iter().map(|&k| orig[k as usize]).collect();
        let mut nodes = Vec::with_capacity(prims.len() / (2 * MAX_LEAF) + 1);
        nodes.push(Node::UNUSED);
        let mut packets = Vec::with_capacity(prims.len() / 4 + 1);
        let depth = flatten(vec![&root], 0, &mut nodes, &mut packets, &tris, pad);
        assert!(depth < MAX_DEPTH, "Bvh::new: tree depth {depth} exceeds the traversal stack");
        drop(root);
        // Every box lies within the bounds padded by `pad` and rounded outward by two f32 ulps.
        let coord_max = [0, 1, 2].map(|k| (bounds.min[k].abs().max(bounds.max[k].abs()) + pad) * (1.0 + 1e-6));

        Bvh { nodes, coord_max, packets, tris, ids, bounds }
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
        let pa = p.to_array();
        // Deferred children and their box distance; entries `..sp` are initialised.
        let mut stack = [MaybeUninit::<(Child, f64)>::uninit(); STACK];
        let mut sp = 0usize;
        let mut cur = Child::ROOT;
        loop {
            if !cur.is_leaf() {
                let n = &self.nodes[cur.index as usize];
                let d2 = box_dist2(n, pa);
                let mut mask = 0u32;
                for l in 0..WIDTH {
                    mask |= ((d2[l] <= best_d2 && n.count[l] != EMPTY) as u32) << l;
                }
                if mask != 0 {
                    let (lanes, m) = sorted_lanes(mask, &d2);
                    for &l in lanes[1..m].iter().rev() {
                        stack[sp].write((n.child(l), d2[l]));
                        sp += 1;
                    }
                    cur = n.child(lanes[0]);
                    continue;
                }
            } else {
                for i in cur.slots() {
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
            }
            loop {
                if sp == 0 {
                    return (best_tri != u32::MAX).then(|| ClosestPoint { point: best_q, triangle: best_tri, barycentric: best_w, distance: best_d2.sqrt() });
                }
                sp -= 1;
                // SAFETY: entries below the old `sp` were written above.
                let (c, d) = unsafe { stack[sp].assume_init() };
                if d <= best_d2 {
                    cur = c;
                    break;
                }
            }
        }
    }

    /// [`Bvh::closest_point`] for every query, in parallel (rayon), order preserved (large
    /// batches are processed in Morton order internally; results are identical).
    pub fn closest_points(&self, ps: &[DVec3], max_dist_abs: f64) -> Vec<Option<ClosestPoint>> {
        run_batch(
            ps.len(),
            |i| ps[i],
            self.bounds,
            |i| ps[i],
            |qs, rs| {
                for (r, &(_, p)) in rs.iter_mut().zip(qs) {
                    *r = self.closest_point(p, max_dist_abs);
                }
            },
        )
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
        self.cast_batch::<false>(origins, dirs, t_min, t_max, |_, _, _| true)
    }

    /// Both first hits from `origin`: `(ray_hit(origin, dir, 0, t_max), ray_hit(origin, −dir, 0,
    /// t_max))`, bit-identical to the two calls, in one traversal that shares the nodes both
    /// rays pass through (the sheared-frame test of `−dir` is the exact negation of `dir`'s, so
    /// each triangle is tested once for both sides). The second hit's `t` is in units of `−dir`
    /// (non-negative).
    pub fn ray_hit_both_ways(&self, origin: DVec3, dir: DVec3, t_max: f64) -> (Option<RayHit>, Option<RayHit>) {
        match self.both_ways_cast(origin, dir, t_max) {
            Some((pre, q)) => self.both_ways_hits(&self.traverse(&pre, q)),
            None => (None, None),
        }
    }

    /// The prepared ray and initial state of [`Bvh::ray_hit_both_ways`]; `None` when nothing
    /// can be hit.
    #[inline(always)]
    fn both_ways_cast(&self, origin: DVec3, dir: DVec3, t_max: f64) -> Option<(RayPre, BothWays)> {
        if self.tris.is_empty() || !origin.is_finite() || !dir.is_finite() || dir == DVec3::ZERO || !(0.0 <= t_max) {
            return None;
        }
        Some((RayPre::new(origin, dir, self.coord_max), BothWays { kp: t_max, kn: t_max, tp: u32::MAX, tn: u32::MAX, bp: None, bn: None }))
    }

    fn both_ways_hits(&self, q: &BothWays) -> (Option<RayHit>, Option<RayHit>) {
        (q.bp.map(|c| self.hit(c, 1.0)), q.bn.map(|c| self.hit(c, -1.0)))
    }

    /// [`Bvh::ray_hit_both_ways`] for every `(origins[i], dirs[i])`, in parallel, order preserved
    /// (Morton order internally for large batches). Panics if the slices differ in length.
    pub fn ray_hits_both_ways(&self, origins: &[DVec3], dirs: &[DVec3], t_max: f64) -> Vec<(Option<RayHit>, Option<RayHit>)> {
        assert_eq!(origins.len(), dirs.len(), "ray_hits_both_ways: origins and dirs differ in length");
        self.run_rays(origins, dirs, |qs, rs| {
            self.interleave(qs.len(), |k| self.both_ways_cast(qs[k].1.0, qs[k].1.1, t_max), |q| q.map_or((None, None), |q| self.both_ways_hits(&q)), rs)
        })
    }

    /// [`Bvh::line_hit`] for every `(origins[i], dirs[i])`, in parallel, order preserved (large
    /// batches run in Morton order of the origins internally; results are identical).
    /// Panics if the slices differ in length.
    pub fn line_hits(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits: origins and dirs differ in length");
        self.cast_batch::<true>(origins, dirs, -max_t, max_t, |_, _, _| true)
    }

    /// [`Bvh::line_hit_filtered`] for every query; `accept(query, triangle, t)` gets the query's
    /// index. Parallel, order preserved. Panics if the slices differ in length.
    pub fn line_hits_filtered(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64, accept: impl Fn(usize, u32, f64) -> bool + Sync) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits_filtered: origins and dirs differ in length");
        self.cast_batch::<true>(origins, dirs, -max_t, max_t, accept)
    }

    /// The batch form of [`Bvh::cast`] (`accept(query, triangle, t)`): Morton order, blocks,
    /// interleaved casts (see the module docs).
    fn cast_batch<const LINE: bool>(
        &self,
        origins: &[DVec3],
        dirs: &[DVec3],
        lo: f64,
        hi: f64,
        accept: impl Fn(usize, u32, f64) -> bool + Sync,
    ) -> Vec<Option<RayHit>> {
        self.run_rays(origins, dirs, |qs, rs| {
            // One predicate per block position, each knowing its query's index.
            let accepts: Vec<_> = qs
                .iter()
                .map(|&(i, _)| {
                    let accept = &accept;
                    move |f: u32, t: f64| accept(i, f, t)
                })
                .collect();
            self.interleave(
                qs.len(),
                |k| self.nearest_cast::<LINE, _>(qs[k].1.0, qs[k].1.1, lo, hi, &accepts[k]),
                |q| q.and_then(|q| q.best).map(|c| self.hit(c, 1.0)),
                rs,
            )
        })
    }

    /// [`run_batch`] over rays: Morton order of the origins; each block gets `(i, (origin, dir))`.
    fn run_rays<R: Copy + Default + Send + Sync>(
        &self,
        origins: &[DVec3],
        dirs: &[DVec3],
        block: impl Fn(&[(usize, (DVec3, DVec3))], &mut [R]) + Sync,
    ) -> Vec<R> {
        run_batch(origins.len(), |i| origins[i], self.bounds, |i| (origins[i], dirs[i]), block)
    }

    /// [`Bvh::line_hit_filtered`] for every query on the calling thread, in the given order
    /// (no sort, no threads: for callers that are already parallel and whose queries are
    /// already coherent, e.g. texels in raster order); the casts are interleaved as in the
    /// batch forms. `accept(triangle, t, dir)` gets the query's direction. Panics if the slices
    /// differ in length.
    pub(crate) fn line_hits_filtered_here(
        &self,
        origins: &[DVec3],
        dirs: &[DVec3],
        max_t: f64,
        accept: impl Fn(u32, f64, DVec3) -> bool,
    ) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits_filtered_here: origins and dirs differ in length");
        let accepts: Vec<_> = dirs
            .iter()
            .map(|&d| {
                let accept = &accept;
                move |f: u32, t: f64| accept(f, t, d)
            })
            .collect();
        let mut out = vec![None; origins.len()];
        self.interleave(
            origins.len(),
            |k| self.nearest_cast::<true, _>(origins[k], dirs[k], -max_t, max_t, &accepts[k]),
            |q| q.and_then(|q| q.best).map(|c| self.hit(c, 1.0)),
            &mut out,
        );
        out
    }

    /// Ray (`LINE = false`: key `t`, `t ∈ [lo, hi]`) or line (`LINE = true`: key `|t|`,
    /// `|t| ≤ hi`, `lo = −hi`) traversal, nearest accepted hit.
    #[inline(always)]
    fn cast<const LINE: bool, F: Fn(u32, f64) -> bool>(&self, org: DVec3, dir: DVec3, lo: f64, hi: f64, accept: &F) -> Option<RayHit> {
        let (pre, q) = self.nearest_cast::<LINE, F>(org, dir, lo, hi, accept)?;
        self.traverse(&pre, q).best.map(|c| self.hit(c, 1.0))
    }

    /// The prepared ray and initial state of [`Bvh::cast`]; `None` when nothing can be hit.
    #[inline(always)]
    fn nearest_cast<'a, const LINE: bool, F: Fn(u32, f64) -> bool>(
        &self,
        org: DVec3,
        dir: DVec3,
        lo: f64,
        hi: f64,
        accept: &'a F,
    ) -> Option<(RayPre, Nearest<'a, LINE, F>)> {
        if self.tris.is_empty() || !org.is_finite() || !dir.is_finite() || dir == DVec3::ZERO || !(lo <= hi) {
            return None;
        }
        Some((RayPre::new(org, dir, self.coord_max), Nearest { lo, best_key: hi, best_tri: u32::MAX, best: None, accept }))
    }

    /// Prefetches a child's node or leaf triangles.
    #[inline(always)]
    fn prefetch(&self, c: Child) {
        if !c.is_leaf() {
            prefetch(self.nodes.as_ptr().wrapping_add(c.index as usize), std::mem::size_of::<Node>());
        } else {
            prefetch(self.packets.as_ptr().wrapping_add(c.packet()), std::mem::size_of::<Packet>());
            prefetch(self.tris.as_ptr().wrapping_add(c.index as usize), c.slots().len() * std::mem::size_of::<[DVec3; 3]>());
        }
    }

    /// Depth-first traversal for a cast (see [`Walk`]); returns the final state of `q`.
    #[inline(always)]
    fn traverse<Q: CastQuery>(&self, pre: &RayPre, q: Q) -> Q {
        let mut stack = [MaybeUninit::uninit(); STACK];
        let mut w = Walk::new(*pre, q);
        while w.step(self, &mut stack) {}
        w.q
    }

    /// Runs casts `0..n` (`start(k)`: the prepared ray and initial state, `None` for a cast
    /// that cannot hit) [`INTERLEAVE`] at a time, one node or leaf of each in turn, so that
    /// while one waits for its next node from memory the others compute. `done` turns a final
    /// state (or `None`) into result `out[k]`. Each result is the one [`Bvh::traverse`] gives.
    fn interleave<Q: CastQuery, T>(&self, n: usize, start: impl Fn(usize) -> Option<(RayPre, Q)>, done: impl Fn(Option<Q>) -> T, out: &mut [T]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the feature was detected.
            return unsafe { self.interleave_avx2(n, start, done, out) };
        }
        self.interleave_impl(n, start, done, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn interleave_avx2<Q: CastQuery, T>(&self, n: usize, start: impl Fn(usize) -> Option<(RayPre, Q)>, done: impl Fn(Option<Q>) -> T, out: &mut [T]) {
        self.interleave_impl(n, start, done, out)
    }

    #[inline(always)]
    fn interleave_impl<Q: CastQuery, T>(&self, n: usize, start: impl Fn(usize) -> Option<(RayPre, Q)>, done: impl Fn(Option<Q>) -> T, out: &mut [T]) {
        let mut stacks = [[MaybeUninit::uninit(); STACK]; INTERLEAVE];
        let mut walks: [Option<(usize, Walk<Q>)>; INTERLEAVE] = std::array::from_fn(|_| None);
        let mut next = 0;
        loop {
            let mut busy = false;
            for (slot, stack) in walks.iter_mut().zip(stacks.iter_mut()) {
                while slot.is_none() && next < n {
                    match start(next) {
                        Some((pre, q)) => *slot = Some((next, Walk::new(pre, q))),
                        None => out[next] = done(None),
                    }
                    next += 1;
                }
                let Some((_, w)) = slot else { continue };
                busy = true;
                if !w.step(self, stack) {
                    if let Some((k, w)) = slot.take() {
                        out[k] = done(Some(w.q));
                    }
                }
            }
            if !busy {
                return;
            }
        }
    }
}

/// Casts interleaved per thread by [`Bvh::interleave`].
const INTERLEAVE: usize = 8;

/// A deferred child of a cast and its `[a, b]`.
type Deferred = (Child, f32, f32);

/// One cast in progress, as a resumable depth-first traversal: children whose box meets the
/// cast's current interval are visited nearest first, the rest deferred on a fixed stack with
/// their interval and skipped when popped if the interval has shrunk past them; leaves go to
/// `q`, through the `f32` prefilter.
struct Walk<Q> {
    pre: RayPre,
    q: Q,
    /// The node or leaf to visit next (already prefetched).
    cur: Child,
    /// The interval of `q` and its `f32` outward rounding.
    lo: f64,
    hi: f64,
    lo32: f32,
    hi32: f32,
    /// Stack entries `..sp` are initialised.
    sp: usize,
}

impl<Q: CastQuery> Walk<Q> {
    fn new(pre: RayPre, q: Q) -> Walk<Q> {
        let (lo, hi) = q.interval();
        Walk { pre, q, cur: Child::ROOT, lo, hi, lo32: f32_down(lo), hi32: f32_up(hi), sp: 0 }
    }

    /// Visits `cur` and picks the next node or leaf (prefetching it); false when done.
    #[inline(always)]
    fn step(&mut self, bvh: &Bvh, stack: &mut [MaybeUninit<Deferred>; STACK]) -> bool {
        let cur = self.cur;
        if !cur.is_leaf() {
            let n = &bvh.nodes[cur.index as usize];
            let (a, b) = self.pre.slabs(n, self.lo32, self.hi32);
            let mut mask = 0u32;
            for l in 0..WIDTH {
                mask |= ((a[l] <= b[l]) as u32) << l;
            }
            if mask != 0 {
                // The hit children's node or triangles are read soon: fetch them now.
                let mut bits = mask;
                while bits != 0 {
                    bvh.prefetch(n.child(bits.trailing_zeros() as usize));
                    bits &= bits - 1;
                }
                if mask & (mask - 1) == 0 {
                    self.cur = n.child(mask.trailing_zeros() as usize);
                    return true;
                }
                // Rays: by entry `t`; lines: by `|t|` of the interval's end nearest to 0.
                let key: [f32; WIDTH] = if Q::ABS {
                    std::array::from_fn(|l| {
                        let k = if a[l] > -b[l] { a[l] } else { -b[l] };
                        if k > 0.0 { k } else { 0.0 }
                    })
                } else {
                    a
                };
                let (lanes, m) = sorted_lanes(mask, &key);
                for &l in lanes[1..m].iter().rev() {
                    stack[self.sp].write((n.child(l), a[l], b[l]));
                    self.sp += 1;
                }
                self.cur = n.child(lanes[0]);
                return true;
            }
        } else {
            let cand = self.pre.candidates(&bvh.packets[cur.packet()], cur.slots().len());
            if cand != 0 {
                self.q.leaf(bvh, &self.pre, cur.index as usize, cand);
                let (lo, hi) = self.q.interval();
                if (lo, hi) != (self.lo, self.hi) {
                    (self.lo, self.hi) = (lo, hi);
                    (self.lo32, self.hi32) = (f32_down(lo), f32_up(hi));
                }
            }
        }
        while self.sp > 0 {
            self.sp -= 1;
            // SAFETY: entries below the old `sp` were written above.
            let (c, a, b) = unsafe { stack[self.sp].assume_init() };
            // Still meeting the (shrinking) interval? Conservative: `[a, b]` was computed
            // against a wider one.
            if a as f64 <= self.hi && b as f64 >= self.lo {
                self.cur = c;
                return true;
            }
        }
        false
    }
}

/// The slots `start + l` for the set bits `l` of `lanes`, in increasing order.
#[inline(always)]
fn slots(start: usize, lanes: u32) -> impl Iterator<Item = usize> {
    let mut bits = lanes;
    std::iter::from_fn(move || {
        (bits != 0).then(|| {
            let l = bits.trailing_zeros() as usize;
            bits &= bits - 1;
            start + l
        })
    })
}

/// A cast's state during [`Bvh::traverse`]: the parameter interval still of interest, and
/// what testing a leaf's triangles does to it.
trait CastQuery {
    /// Order children by the `|t|` of their nearest point (lines), not by entry `t` (rays).
    const ABS: bool;
    /// `[lo, hi]`: only hits with `t` in it can still improve the result.
    fn interval(&self) -> (f64, f64);
    /// Tests the triangles of leaf slots `start + l` for the bits `l` of `lanes`.
    fn leaf(&mut self, bvh: &Bvh, pre: &RayPre, start: usize, lanes: u32);
}

/// Nearest accepted hit along a ray (`LINE = false`: key `t`, `t ≥ lo`) or a line (`LINE =
/// true`: key `|t|`); ties by the lowest triangle id.
struct Nearest<'a, const LINE: bool, F> {
    lo: f64,
    best_key: f64,
    best_tri: u32,
    best: Option<Candidate>,
    accept: &'a F,
}

impl<const LINE: bool, F: Fn(u32, f64) -> bool> CastQuery for Nearest<'_, LINE, F> {
    const ABS: bool = LINE;

    #[inline(always)]
    fn interval(&self) -> (f64, f64) {
        (if LINE { -self.best_key } else { self.lo }, self.best_key)
    }

    #[inline(always)]
    fn leaf(&mut self, bvh: &Bvh, pre: &RayPre, start: usize, lanes: u32) {
        for i in slots(start, lanes) {
            if let Some((t, u, v, w, inv_det)) = pre.triangle(&bvh.tris[i]) {
                let key = if LINE { t.abs() } else { t };
                let id = bvh.ids[i];
                if (LINE || t >= self.lo) && (key < self.best_key || (key == self.best_key && id < self.best_tri)) && (self.accept)(id, t) {
                    self.best_key = key;
                    self.best_tri = id;
                    self.best = Some((i, t, u, v, w, inv_det));
                }
            }
        }
    }
}

/// Both first hits from the origin, along `dir` (`t ≥ 0`, key `t`) and along `−dir` (`t ≤ 0`,
/// key `−t`), each within its own shrinking limit; ties by the lowest triangle id.
struct BothWays {
    kp: f64,
    kn: f64,
    tp: u32,
    tn: u32,
    bp: Option<Candidate>,
    bn: Option<Candidate>,
}

impl CastQuery for BothWays {
    const ABS: bool = true;

    #[inline(always)]
    fn interval(&self) -> (f64, f64) {
        (-self.kn, self.kp)
    }

    #[inline(always)]
    fn leaf(&mut self, bvh: &Bvh, pre: &RayPre, start: usize, lanes: u32) {
        for i in slots(start, lanes) {
            if let Some((t, u, v, w, inv_det)) = pre.triangle(&bvh.tris[i]) {
                let id = bvh.ids[i];
                if t >= 0.0 && (t < self.kp || (t == self.kp && id < self.tp)) {
                    self.kp = t;
                    self.tp = id;
                    self.bp = Some((i, t, u, v, w, inv_det));
                }
                if t <= 0.0 && (-t < self.kn || (-t == self.kn && id < self.tn)) {
                    self.kn = -t;
                    self.tn = id;
                    self.bn = Some((i, t, u, v, w, inv_det));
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
        assert_eq!(std::mem::size_of::<Node>(), 256);
        assert_eq!(std::mem::align_of::<Node>(), 64);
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
        let pre = RayPre::new(o, d, [0.0; 3]);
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
            let ours = RayPre::new(o, d, [0.0; 3]).triangle(&[a, b, c]).map(|h| h.0);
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
                ((bvh.nodes, bvh.packets, bvh.ids), cp, lh)
            })
        };
        let one = run(1);
        let two = run(2);
        assert!(one == two, "results depend on the thread count");
        // Large batches run in Morton order internally: still the single-query answers, in order.
        assert!(ps.len() >= BATCH_SORT_MIN);
        let bvh = Bvh::new(&pos, &tri);
        for i in 0..ps.len() {
            assert_eq!(one.1[i], bvh.closest_point(ps[i], f64::INFINITY));
            assert_eq!(one.2[i], bvh.line_hit(ps[i], ds[i], f64::INFINITY));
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
        // Depth of the binary build tree (the median fallback starts at SAH_MAX_DEPTH) and of
        // the 8-wide tree made from it.
        fn build_depth(b: &BNode) -> usize {
            match b {
                BNode::Leaf { .. } => 0,
                BNode::Inner { kids, .. } => 1 + build_depth(&kids[0]).max(build_depth(&kids[1])),
            }
        }
        fn depth(bvh: &Bvh, i: u32) -> usize {
            let n = &bvh.nodes[i as usize];
            (0..WIDTH).filter(|&k| n.count[k] == 0).map(|k| 1 + depth(bvh, n.index[k])).max().unwrap_or(0)
        }
        let prims: Vec<Prim> = tri
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| pos[i as usize]);
                Prim { lo: a.min(b).min(c), hi: a.max(b).max(c), c: (a + b + c) / 3.0 }
            })
            .collect();
        let bd = build_depth(&build_rec(&prims, &mut (0..prims.len() as u32).collect::<Vec<_>>(), 0, 0));
        assert!(bd > SAH_MAX_DEPTH && bd <= 62, "build depth {bd}: the median fallback is not exercised");
        let d = depth(&bvh, 0);
        assert!(d <= bd && d < MAX_DEPTH, "depth {d} of the 8-wide tree");
        let p = DVec3::new(0.5, 0.3, 0.0);
        assert_eq!(bvh.closest_point(p, f64::INFINITY), brute_closest(&pos, &tri, p, f64::INFINITY));
        for x in [1000f64.powi(2) + 0.2, 1000f64.powi(4) + 0.2] {
            let o = DVec3::new(x, 1.1, 1.0);
            let h = bvh.ray_hit(o, -DVec3::Z, 0.0, 5.0);
            assert_eq!(h, brute_cast(&pos, &tri, o, -DVec3::Z, 0.0, 5.0, false));
            assert!(h.is_some());
        }
    }

    // ---- the f32 fast paths are conservative ----------------------------------------------

    /// A random ray of every kind the casts meet: unit and badly scaled directions, origins near
    /// and far (up to 10⁶ scene sizes), in a scene offset from the coordinate origin.
    fn wild_ray(rng: &mut ChaCha8Rng, offset: DVec3) -> (DVec3, DVec3) {
        let far = 10f64.powf(rng.random_range(-1.0..6.0));
        let o = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * far;
        let mut d = random_dir(rng) * 10f64.powf(rng.random_range(-3.0..3.0));
        if rng.random_bool(0.2) {
            d[rng.random_range(0..3)] *= 1e-7; // nearly parallel to a slab
        }
        (o, d)
    }

    #[test]
    fn f32_slab_test_contains_the_exact_interval() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut checked = 0;
        for case in 0..4000 {
            let offset = if case % 2 == 0 { DVec3::ZERO } else { DVec3::new(1e4, -3e3, 2e4) };
            // Eight random child boxes, sizes from 1e-4 to 1 around the offset.
            let mut n = Node::UNUSED;
            let mut boxes = Vec::new();
            for k in 0..WIDTH {
                let c = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                let h = DVec3::new(rng.random(), rng.random(), rng.random()) * 10f64.powf(rng.random_range(-4.0..0.0));
                let (lo, hi) = (c - h, c + h);
                for a in 0..3 {
                    n.lo[a][k] = f32_down(lo[a]);
                    n.hi[a][k] = f32_up(hi[a]);
                }
                n.count[k] = 0;
                boxes.push([0, 1, 2].map(|a| (n.lo[a][k] as f64, n.hi[a][k] as f64)));
            }
            let coord_max = [0, 1, 2].map(|a| (offset[a].abs() + 2.0) * (1.0 + 1e-6));
            let (o, mut d) = wild_ray(&mut rng, offset);
            if rng.random_bool(0.7) {
                // Aim at a point of one of the boxes.
                let bx = boxes[rng.random_range(0..WIDTH)];
                let q = DVec3::new(rng.random_range(bx[0].0..bx[0].1), rng.random_range(bx[1].0..bx[1].1), rng.random_range(bx[2].0..bx[2].1));
                d = (q - o) * 10f64.powf(rng.random_range(-3.0..3.0));
            }
            let pre = RayPre::new(o, d, coord_max);
            if !pre.fast {
                continue;
            }
            let (lo, hi) = (-rng.random_range(0.0..1e3), rng.random_range(0.0..1e3));
            let (a, b) = pre.slabs(&n, f32_down(lo), f32_up(hi));
            for (k, bx) in boxes.iter().enumerate() {
                // The interval in f64 (its rounding is ~1e-16 relative, far below f32's).
                let (mut ea, mut eb) = (lo, hi);
                for ax in 0..3 {
                    let (p0, p1) = ((bx[ax].0 - o[ax]) / d[ax], (bx[ax].1 - o[ax]) / d[ax]);
                    ea = ea.max(p0.min(p1));
                    eb = eb.min(p0.max(p1));
                }
                if ea <= eb {
                    let slack = 1e-12 * (ea.abs() + eb.abs());
                    assert!(a[k] as f64 <= ea + slack && b[k] as f64 >= eb - slack, "case {case} lane {k}: f32 [{}, {}] misses f64 [{ea}, {eb}]", a[k], b[k]);
                    checked += 1;
                }
            }
            for k in 0..WIDTH {
                // Unused slots never hit.
                let mut u = n;
                u.lo[0][k] = f32::INFINITY;
                u.hi[0][k] = f32::NEG_INFINITY;
                let (ua, ub) = pre.slabs(&u, f32_down(lo), f32_up(hi));
                assert!(!(ua[k] <= ub[k]));
            }
        }
        assert!(checked > 2000, "only {checked} intersecting boxes checked");
    }

    #[test]
    fn triangle_prefilter_keeps_every_exact_hit() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut hits = 0;
        for case in 0..20000 {
            let offset = if case % 2 == 0 { DVec3::ZERO } else { DVec3::new(-2e3, 5e2, 1e4) };
            let scale = 10f64.powf(rng.random_range(-4.0..0.0));
            let tris: Vec<[DVec3; 3]> = (0..WIDTH)
                .map(|_| {
                    let c = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                    [0; 3].map(|_| c + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * scale)
                })
                .collect();
            let count = rng.random_range(1..=WIDTH);
            let p = Packet::new(&tris[..count]);
            // Aim at a corner, an edge point or an interior point of one triangle (the hard
            // cases: the exact test counts edges and corners as inside), from near or far.
            let t = tris[rng.random_range(0..count)];
            let (w1, w2) = match rng.random_range(0..3) {
                0 => (0.0, 0.0),
                1 => (rng.random::<f64>(), 0.0),
                _ => (rng.random::<f64>() * 0.5, rng.random::<f64>() * 0.5),
            };
            let target = t[0] + (t[1] - t[0]) * w1 + (t[2] - t[0]) * w2;
            let (o, mut d) = wild_ray(&mut rng, offset);
            if rng.random_bool(0.7) {
                d = target - o;
            }
            let coord_max = [0, 1, 2].map(|a| (offset[a].abs() + 1.0 + scale) * (1.0 + 1e-6));
            let pre = RayPre::new(o, d, coord_max);
            let cand = pre.candidates(&p, count);
            assert_eq!(cand & !((1u32 << count) - 1), 0, "lanes past the count");
            for (l, t) in tris[..count].iter().enumerate() {
                if pre.triangle(t).is_some() {
                    hits += 1;
                    assert!(cand & (1 << l) != 0, "case {case}: exact hit on lane {l} filtered out");
                }
            }
        }
        assert!(hits > 10000, "only {hits} exact hits checked");
    }

    #[test]
    fn casts_agree_with_brute_force_far_from_the_origin_and_along_axes() {
        // A soup offset by 10⁴ (f32 keeps ~1e-3 there), rays along the axes (the f64 slab path)
        // and from far away (a wide f32 margin): still the brute-force answers.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (pos, tri) = soup(&mut rng, 3000);
        let off = DVec3::new(1e4, -2e4, 5e3);
        let pos: Vec<DVec3> = pos.iter().map(|&p| p + off).collect();
        let bvh = Bvh::new(&pos, &tri);
        for i in 0..3000 {
            let (o, d) = if i % 3 == 0 {
                let mut d = DVec3::ZERO;
                d[i % 2 * 2] = if i % 4 < 2 { 1.0 } else { -1.0 };
                (off + DVec3::new(rng.random(), rng.random(), rng.random()), d)
            } else {
                wild_ray(&mut rng, off + DVec3::splat(0.5))
            };
            assert_eq!(bvh.ray_hit(o, d, 0.0, f64::INFINITY), brute_cast(&pos, &tri, o, d, 0.0, f64::INFINITY, false), "ray {i}");
            assert_eq!(bvh.line_hit(o, d, f64::INFINITY), brute_cast(&pos, &tri, o, d, f64::NEG_INFINITY, f64::INFINITY, true), "line {i}");
        }
    }
}
