//! The build: top-down binned SAH over the triangles' boxes (16 bins per axis, all three
//! axes, median splits from depth 32 on), then the collapse of the binary build tree into the
//! 8-wide [`Node`] layout (see the module docs' "Algorithms").

use glam::DVec3;
use rayon::prelude::*;

use super::layout::{Child, Node, Packet, WIDTH, f32_down, f32_up};
use super::traverse::MAX_DEPTH;
use super::{Bvh, MAX_LEAF};
use crate::mesh::Aabb;

/// SAH bins per axis.
pub(super) const BINS: usize = 16;
/// Depth from which the build uses median splits (bounds the depth to ≤ 62).
pub(super) const SAH_MAX_DEPTH: usize = 32;
/// Subtrees with more triangles than this are built in parallel.
const PAR_BUILD: usize = 4096;
/// Relative cost of a traversal step (two box tests) against one triangle test, for the SAH.
const C_TRAV: f64 = 3.0;

/// The triangles of `triangles` (indices into `positions`) whose corners are all finite:
/// their corners and their input indices. Panics if an index is out of range.
fn finite_corners(positions: &[DVec3], triangles: &[[u32; 3]]) -> (Vec<[DVec3; 3]>, Vec<u32>) {
    let mut corners: Vec<[DVec3; 3]> = Vec::with_capacity(triangles.len());
    let mut orig: Vec<u32> = Vec::with_capacity(triangles.len());
    for (f, t) in triangles.iter().enumerate() {
        let c = [positions[t[0] as usize], positions[t[1] as usize], positions[t[2] as usize]];
        if c.iter().all(|v| v.is_finite()) {
            corners.push(c);
            orig.push(f as u32);
        }
    }
    (corners, orig)
}

/// [`Bvh::new`]: the SAH build, then the flattening into 8-wide nodes and leaf packets.
pub(super) fn build(positions: &[DVec3], triangles: &[[u32; 3]]) -> Bvh {
    assert!(triangles.len() < u32::MAX as usize, "Bvh::new: too many triangles");
    let (corners, orig) = finite_corners(positions, triangles);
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

/// A triangle's box and centroid during the build.
pub(super) struct Prim {
    pub(super) lo: DVec3,
    pub(super) hi: DVec3,
    pub(super) c: DVec3,
}

/// Build tree (before flattening). Leaf ranges are positions in the permuted index array.
pub(super) enum BNode {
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

pub(super) fn build_rec(prims: &[Prim], idx: &mut [u32], offset: usize, depth: usize) -> BNode {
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
