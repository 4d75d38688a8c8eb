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
//! - **Batches** ([`Bvh::closest_points`], [`Bvh::line_hits_filtered`], …) of 2048 queries or more run in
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
//! # Files
//!
//! This file is the API ([`Bvh`], [`Ray`], [`ClosestPoint`], [`RayHit`]) and these docs; the
//! parts live beside it: `layout` (nodes, leaf packets, child references, `f32` rounding),
//! `build` (SAH build and the collapse to 8-wide nodes), `ray` ([`Ray`] and its prepared form
//! with the slab tests), `triangle` (closest point on a triangle, the watertight test and its
//! prefilter), `traverse` (closest-point and cast traversals, the interleaved batch casts),
//! `bench_api` (casts only the benchmarks use: feature `bench-api`) and `tests`. Batches are
//! scheduled by [`crate::batch`] (Morton order, blocks, the shared output buffer), which
//! [`crate::spatial`] uses too.
//!
//! Indices: `triangle` in every result is the index into the `triangles` slice given to
//! [`Bvh::new`]; barycentrics `(w0, w1, w2)` refer to its corners `a, b, c` and sum to 1 (up to
//! rounding): `point = w0·a + w1·b + w2·c`.

// Lane loops index several arrays in step (the shape that vectorises).
#![allow(clippy::needless_range_loop)]

#[cfg(any(test, feature = "bench-api"))]
mod bench_api;
mod build;
mod layout;
mod ray;
#[cfg(test)]
mod tests;
mod traverse;
mod triangle;

use glam::DVec3;

use crate::batch::run_batch;
use crate::mesh::{Aabb, Mesh};
use layout::{Node, Packet};
pub use ray::Ray;
pub use triangle::closest_point_on_triangle;

/// Most triangles in a leaf.
pub const MAX_LEAF: usize = 8;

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
///
/// `t` is the ray parameter, not a distance: the hit is `t` lengths of `dir` from the origin
/// (a distance only when `dir` is unit).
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

impl Bvh {
    /// Builds the BVH (binned SAH) over `triangles`, indices into `positions`.
    ///
    /// Handles no triangles (every query answers `None`) and degenerate triangles. Triangles
    /// with a non-finite corner are left out. Panics if an index is out of range or there are
    /// `u32::MAX` triangles or more.
    pub fn new(positions: &[DVec3], triangles: &[[u32; 3]]) -> Bvh {
        build::build(positions, triangles)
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

    /// Closest point on any triangle to `p`, if one lies within `max_dist_abs` (inclusive;
    /// `f64::INFINITY` for no limit). `None` only if the BVH is empty, nothing is within
    /// `max_dist_abs`, or an argument is NaN / `max_dist_abs < 0`. Ties: lowest triangle index.
    pub fn closest_point(&self, p: DVec3, max_dist_abs: f64) -> Option<ClosestPoint> {
        self.closest_walk(p, max_dist_abs)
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
        self.cast::<false, _>(Ray::new(origin, dir), t_min, t_max, &|_, _| true)
    }

    /// Nearest hit along the whole line `origin + t·dir`, both directions, `|t| ≤ max_t`
    /// (inclusive); the returned `t` is signed. Ties in `|t|`: lowest triangle index.
    pub fn line_hit(&self, origin: DVec3, dir: DVec3, max_t: f64) -> Option<RayHit> {
        self.cast::<true, _>(Ray::new(origin, dir), -max_t, max_t, &|_, _| true)
    }

    /// [`Bvh::line_hit`] keeping only hits that `accept(triangle, t)` approves: the nearest
    /// accepted hit (e.g. reject triangles whose normal disagrees with the query's). `accept` is
    /// called only for hits that would improve the current best, in no specified order.
    pub fn line_hit_filtered(&self, origin: DVec3, dir: DVec3, max_t: f64, accept: impl Fn(u32, f64) -> bool) -> Option<RayHit> {
        self.cast::<true, _>(Ray::new(origin, dir), -max_t, max_t, &accept)
    }

    /// [`Bvh::line_hit_filtered`] for every query; `accept(query, triangle, t)` gets the query's
    /// index. Parallel, order preserved. Panics if the slices differ in length.
    pub fn line_hits_filtered(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64, accept: impl Fn(usize, u32, f64) -> bool + Sync) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits_filtered: origins and dirs differ in length");
        self.cast_batch::<true>(origins, dirs, -max_t, max_t, accept)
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
            |k| self.nearest_cast::<true, _>(Ray::new(origins[k], dirs[k]), -max_t, max_t, &accepts[k]),
            |q| q.and_then(|q| q.best).map(|c| self.hit(c, 1.0)),
            &mut out,
        );
        out
    }
}
