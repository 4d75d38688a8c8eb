//! Casts only the benchmarks and `fr-kernel` use (cargo feature `bench-api`; always in this
//! crate's tests): batches of rays and lines without a filter, and both first hits from an
//! origin in one traversal.

use glam::DVec3;

use super::ray::{Ray, RayPre};
use super::traverse::{Candidate, CastQuery, slots};
use super::{Bvh, RayHit};

impl Bvh {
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
        match self.both_ways_cast(Ray::new(origin, dir), t_max) {
            Some((pre, q)) => self.both_ways_hits(&self.traverse(&pre, q)),
            None => (None, None),
        }
    }

    /// The prepared ray and initial state of [`Bvh::ray_hit_both_ways`]; `None` when nothing
    /// can be hit.
    #[inline(always)]
    fn both_ways_cast(&self, ray: Ray, t_max: f64) -> Option<(RayPre, BothWays)> {
        if self.tris.is_empty() || !ray.castable() || !(0.0 <= t_max) {
            return None;
        }
        Some((RayPre::new(ray, self.coord_max), BothWays { kp: t_max, kn: t_max, tp: u32::MAX, tn: u32::MAX, bp: None, bn: None }))
    }

    fn both_ways_hits(&self, q: &BothWays) -> (Option<RayHit>, Option<RayHit>) {
        (q.bp.map(|c| self.hit(c, 1.0)), q.bn.map(|c| self.hit(c, -1.0)))
    }

    /// [`Bvh::ray_hit_both_ways`] for every `(origins[i], dirs[i])`, in parallel, order preserved
    /// (Morton order internally for large batches). Panics if the slices differ in length.
    pub fn ray_hits_both_ways(&self, origins: &[DVec3], dirs: &[DVec3], t_max: f64) -> Vec<(Option<RayHit>, Option<RayHit>)> {
        assert_eq!(origins.len(), dirs.len(), "ray_hits_both_ways: origins and dirs differ in length");
        self.run_rays(origins, dirs, |qs, rs| {
            self.interleave(qs.len(), |k| self.both_ways_cast(qs[k].1, t_max), |q| q.map_or((None, None), |q| self.both_ways_hits(&q)), rs)
        })
    }

    /// [`Bvh::line_hit`] for every `(origins[i], dirs[i])`, in parallel, order preserved (large
    /// batches run in Morton order of the origins internally; results are identical).
    /// Panics if the slices differ in length.
    pub fn line_hits(&self, origins: &[DVec3], dirs: &[DVec3], max_t: f64) -> Vec<Option<RayHit>> {
        assert_eq!(origins.len(), dirs.len(), "line_hits: origins and dirs differ in length");
        self.cast_batch::<true>(origins, dirs, -max_t, max_t, |_, _, _| true)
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
