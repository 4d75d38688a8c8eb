//! k-d tree over points (kiddo), built once and queried many times (every ICP iteration,
//! every regional search).

use glam::DVec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::Aabb;
pub use crate::batch::morton_order;
use crate::batch::run_in_order;

/// An immutable k-d tree over a point set.
pub struct PointTree {
    tree: Option<ImmutableKdTree<f64, 3>>,
    points: Vec<DVec3>,
    bounds: Aabb,
}

impl PointTree {
    /// Builds the tree (the points are copied). Non-finite points must be rejected before.
    pub fn new(points: &[DVec3]) -> PointTree {
        let arr: Vec<[f64; 3]> = points.iter().map(|p| p.to_array()).collect();
        // kiddo fails only on an empty slice (or more than u32::MAX points): no tree, every
        // query answers None.
        // Built in parallel from 32 768 points on (kiddo's default starts at 262 144).
        let tree = if arr.is_empty() { None } else { ImmutableKdTree::builder().with_parallel_construction_threshold(1 << 15).build_from_slice(&arr).ok() };
        PointTree { tree, points: points.to_vec(), bounds: Aabb::from_points(points) }
    }

    /// The indexed points.
    pub fn points(&self) -> &[DVec3] {
        &self.points
    }

    /// Bounding box of the points.
    pub fn bounds(&self) -> Aabb {
        self.bounds
    }

    /// Nearest point: `(index, squared distance)`, `None` for an empty tree.
    #[inline]
    pub fn nearest(&self, p: DVec3) -> Option<(u32, f64)> {
        let r = self.tree.as_ref()?.query(&p.to_array()).nearest_one::<SquaredEuclidean<f64>>().execute();
        Some((r.item, r.distance))
    }

    /// Nearest point of every query, in parallel, order preserved. Large batches run in Morton
    /// order of the queries internally (cache-friendly; the results are the same). Benchmarks
    /// only (cargo feature `bench-api`): the pipeline keeps its order across ICP iterations
    /// ([`PointTree::nearest_in_order`]).
    #[cfg(any(test, feature = "bench-api"))]
    pub fn nearest_batch(&self, ps: &[DVec3]) -> Vec<Option<(u32, f64)>> {
        if ps.len() < 2048 {
            return ps.par_iter().with_min_len(256).map(|&p| self.nearest(p)).collect();
        }
        self.nearest_in_order(ps, &morton_order(ps.len(), |i| ps[i], Aabb::from_points(ps)))
    }

    /// Nearest point of every query, computed in the order `order` (a permutation of the query
    /// indices, e.g. a [`morton_order`] kept across ICP iterations), returned by query index.
    /// The order changes the speed only, never a result. Panics if `order` is not a
    /// permutation of `0..ps.len()`.
    pub fn nearest_in_order(&self, ps: &[DVec3], order: &[u32]) -> Vec<Option<(u32, f64)>> {
        assert_eq!(ps.len(), order.len(), "nearest_in_order: order is not a permutation of the queries");
        run_in_order(order, |i| ps[i], |_, p| self.nearest(p))
    }

    /// The `k` nearest points to `p`, nearest first: `(index, squared distance)`; fewer when the
    /// tree has fewer points, none when `k` is 0 or the tree is empty.
    pub fn nearest_n(&self, p: DVec3, k: usize) -> Vec<(u32, f64)> {
        let (Some(tree), Some(k)) = (&self.tree, std::num::NonZeroUsize::new(k)) else { return Vec::new() };
        tree.query(&p.to_array()).nearest_n::<SquaredEuclidean<f64>>(k).execute().into_iter().map(|r| (r.item, r.distance)).collect()
    }

    /// Indices of all points within `radius_abs` of `p` (unsorted).
    pub fn within(&self, p: DVec3, radius_abs: f64) -> Vec<u32> {
        let Some(tree) = &self.tree else { return Vec::new() };
        tree.query(&p.to_array()).within::<SquaredEuclidean<f64>>(radius_abs * radius_abs).unsorted().execute().into_iter().map(|r| r.item).collect()
    }
}

/// Deterministic farthest-point sampling: `k` indices spread evenly over `points`, starting from
/// the point farthest from the centroid. Returns all indices when `k ≥ points.len()`.
pub fn farthest_point_sample(points: &[DVec3], k: usize) -> Vec<u32> {
    if k >= points.len() {
        return (0..points.len() as u32).collect();
    }
    if k == 0 {
        return Vec::new();
    }
    let c = points.iter().copied().sum::<DVec3>() / points.len() as f64;
    let first = argmax(points.iter().map(|p| p.distance_squared(c)));
    let mut out = vec![first as u32];
    let mut d: Vec<f64> = points.iter().map(|p| p.distance_squared(points[first])).collect();
    while out.len() < k {
        let i = argmax(d.iter().copied());
        out.push(i as u32);
        let pi = points[i];
        d.par_iter_mut().with_min_len(4096).zip(points.par_iter()).for_each(|(di, p)| *di = di.min(p.distance_squared(pi)));
    }
    out
}

/// Index of the largest value (first one on ties).
fn argmax(values: impl Iterator<Item = f64>) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (i, v) in values.enumerate() {
        if v > best.1 {
            best = (i, v);
        }
    }
    best.0
}

/// An even spatial subset of about `max_points` of `points` (at most `max_points`): the first
/// point (in index order) of every occupied cell of a cubic grid whose cell size is chosen so
/// that the occupied cells number at most `max_points`. Deterministic; indices in increasing order.
pub fn voxel_subsample(points: &[DVec3], max_points: usize) -> Vec<u32> {
    if points.len() <= max_points {
        return (0..points.len() as u32).collect();
    }
    let b = Aabb::from_points(points);
    let diag = b.diagonal().max(f64::MIN_POSITIVE);
    // Points on a surface: occupied cells grow like (extent / h)²; start there and correct.
    let mut h = diag / (max_points.max(1) as f64).sqrt();
    loop {
        let mut seen = std::collections::HashSet::with_capacity(2 * max_points);
        let mut keep = Vec::with_capacity(max_points);
        for (i, p) in points.iter().enumerate() {
            let c = ((*p - b.min) / h).floor();
            if seen.insert((c.x as i64, c.y as i64, c.z as i64)) {
                keep.push(i as u32);
                if keep.len() > max_points {
                    break;
                }
            }
        }
        if keep.len() <= max_points {
            return keep;
        }
        h *= 1.15;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn voxel_subsample_is_even_bounded_and_deterministic() {
        // A 300 × 300 grid on a plane (90 000 points) cut to at most 5 000.
        let pts: Vec<DVec3> = (0..90_000).map(|i| DVec3::new((i % 300) as f64, (i / 300) as f64, 0.0)).collect();
        let s = voxel_subsample(&pts, 5000);
        assert!(s.len() <= 5000 && s.len() >= 2500, "{} points", s.len());
        assert_eq!(s, voxel_subsample(&pts, 5000));
        assert!(s.windows(2).all(|w| w[0] < w[1]));
        // Even: every grid point is within a cell diagonal of a kept one (cells here are about 6 wide).
        let kept: Vec<DVec3> = s.iter().map(|&i| pts[i as usize]).collect();
        let tree = PointTree::new(&kept);
        let worst = pts.iter().map(|&p| tree.nearest(p).unwrap().1.sqrt()).fold(0.0, f64::max);
        assert!(worst <= 6.0 * 2f64.sqrt(), "worst gap {worst}");
        assert_eq!(voxel_subsample(&pts[..100], 5000).len(), 100);
    }

    #[test]
    fn farthest_point_sample_spreads_and_is_deterministic() {
        let pts: Vec<DVec3> = (0..100).map(|i| DVec3::new(i as f64, 0.0, 0.0)).collect();
        let s = farthest_point_sample(&pts, 3);
        assert_eq!(s, vec![0, 99, 49]);
        assert_eq!(farthest_point_sample(&pts, 500).len(), 100);
    }

    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<DVec3> = (0..3000).map(|_| DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let tree = PointTree::new(&pts);
        for _ in 0..500 {
            let q = DVec3::new(rng.random(), rng.random(), rng.random()) * 1.4 - 0.2;
            let (i, d2) = tree.nearest(q).unwrap();
            let best = pts.iter().map(|p| p.distance_squared(q)).fold(f64::INFINITY, f64::min);
            assert_eq!(d2, best);
            assert_eq!(pts[i as usize].distance_squared(q), best);
            let mut w = tree.within(q, 0.1);
            w.sort();
            let bf: Vec<u32> = (0..pts.len() as u32).filter(|&k| pts[k as usize].distance_squared(q) <= 0.01).collect();
            assert_eq!(w, bf);
        }
        assert!(PointTree::new(&[]).nearest(DVec3::ZERO).is_none());
        // Batches (Morton order inside for large ones) equal single queries, in input order.
        let qs: Vec<DVec3> = (0..5000).map(|_| DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let batch = tree.nearest_batch(&qs);
        assert!(qs.iter().zip(&batch).all(|(q, b)| tree.nearest(*q) == *b));
        let rev: Vec<u32> = (0..qs.len() as u32).rev().collect();
        assert_eq!(tree.nearest_in_order(&qs, &rev), batch);
    }
}
