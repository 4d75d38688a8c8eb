//! Traversals: the closest-point walk, and the casts' resumable depth-first walk ([`Walk`])
//! with its two kinds of state ([`CastQuery`]: nearest accepted hit, both first hits), run one
//! at a time or interleaved eight per thread for batches (see the module docs' "Algorithms").

use std::mem::MaybeUninit;

use glam::DVec3;

use super::layout::{Child, EMPTY, Node, Packet, WIDTH, f32_down, f32_up};
use super::ray::{Ray, RayPre};
use super::triangle::closest_point_on_triangle;
use super::{Bvh, ClosestPoint, RayHit};
use crate::batch::run_batch;

/// Deepest tree the traversal stack allows (the tree is no deeper than the binary build tree, ≤ 62).
pub(super) const MAX_DEPTH: usize = 64;
/// Traversal stack entries (deferred children): each node visit defers at most `WIDTH − 1`.
pub(super) const STACK: usize = (WIDTH - 1) * MAX_DEPTH + 1;

/// A triangle hit during a cast: leaf slot, `t`, the unnormalised barycentrics `U, V, W` and
/// `1/(U+V+W)` of [`RayPre::triangle`].
pub(super) type Candidate = (usize, f64, f64, f64, f64, f64);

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

impl Bvh {
    /// The hit record of a cast's best candidate; `sign` −1 turns the `t` of a backward hit
    /// (found along `dir`) into one along `−dir`.
    #[inline]
    pub(super) fn hit(&self, (i, t, u, v, w, inv_det): Candidate, sign: f64) -> RayHit {
        let [a, b, c] = self.tris[i];
        let bary = DVec3::new(u * inv_det, v * inv_det, w * inv_det);
        RayHit { t: sign * t, point: a * bary.x + b * bary.y + c * bary.z, triangle: self.ids[i], barycentric: bary }
    }

    /// [`Bvh::closest_point`]: depth-first, nearest child box first, children farther than
    /// the best distance so far skipped.
    #[inline]
    pub(super) fn closest_walk(&self, p: DVec3, max_dist_abs: f64) -> Option<ClosestPoint> {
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

    /// The batch form of [`Bvh::cast`] (`accept(query, triangle, t)`): Morton order, blocks,
    /// interleaved casts (see the module docs).
    pub(super) fn cast_batch<const LINE: bool>(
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
            self.interleave(qs.len(), |k| self.nearest_cast::<LINE, _>(qs[k].1, lo, hi, &accepts[k]), |q| q.and_then(|q| q.best).map(|c| self.hit(c, 1.0)), rs)
        })
    }

    /// [`run_batch`] over rays: Morton order of the origins; each block gets `(i, ray)`.
    pub(super) fn run_rays<R: Copy + Default + Send + Sync>(
        &self,
        origins: &[DVec3],
        dirs: &[DVec3],
        block: impl Fn(&[(usize, Ray)], &mut [R]) + Sync,
    ) -> Vec<R> {
        run_batch(origins.len(), |i| origins[i], self.bounds, |i| Ray::new(origins[i], dirs[i]), block)
    }

    /// Ray (`LINE = false`: key `t`, `t ∈ [lo, hi]`) or line (`LINE = true`: key `|t|`,
    /// `|t| ≤ hi`, `lo = −hi`) traversal, nearest accepted hit.
    #[inline(always)]
    pub(super) fn cast<const LINE: bool, F: Fn(u32, f64) -> bool>(&self, ray: Ray, lo: f64, hi: f64, accept: &F) -> Option<RayHit> {
        let (pre, q) = self.nearest_cast::<LINE, F>(ray, lo, hi, accept)?;
        self.traverse(&pre, q).best.map(|c| self.hit(c, 1.0))
    }

    /// The prepared ray and initial state of [`Bvh::cast`]; `None` when nothing can be hit.
    #[inline(always)]
    pub(super) fn nearest_cast<'a, const LINE: bool, F: Fn(u32, f64) -> bool>(
        &self,
        ray: Ray,
        lo: f64,
        hi: f64,
        accept: &'a F,
    ) -> Option<(RayPre, Nearest<'a, LINE, F>)> {
        if self.tris.is_empty() || !ray.castable() || !(lo <= hi) {
            return None;
        }
        Some((RayPre::new(ray, self.coord_max), Nearest { lo, best_key: hi, best_tri: u32::MAX, best: None, accept }))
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
    pub(super) fn traverse<Q: CastQuery>(&self, pre: &RayPre, q: Q) -> Q {
        let mut stack = [MaybeUninit::uninit(); STACK];
        let mut w = Walk::new(*pre, q);
        while w.step(self, &mut stack) {}
        w.q
    }

    /// Runs casts `0..n` (`start(k)`: the prepared ray and initial state, `None` for a cast
    /// that cannot hit) [`INTERLEAVE`] at a time, one node or leaf of each in turn, so that
    /// while one waits for its next node from memory the others compute. `done` turns a final
    /// state (or `None`) into result `out[k]`. Each result is the one [`Bvh::traverse`] gives.
    pub(super) fn interleave<Q: CastQuery, T>(&self, n: usize, start: impl Fn(usize) -> Option<(RayPre, Q)>, done: impl Fn(Option<Q>) -> T, out: &mut [T]) {
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::has_avx2() {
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
                if !w.step(self, stack)
                    && let Some((k, w)) = slot.take()
                {
                    out[k] = done(Some(w.q));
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
pub(super) struct Walk<Q> {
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
pub(super) fn slots(start: usize, lanes: u32) -> impl Iterator<Item = usize> {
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
pub(super) trait CastQuery {
    /// Order children by the `|t|` of their nearest point (lines), not by entry `t` (rays).
    const ABS: bool;
    /// `[lo, hi]`: only hits with `t` in it can still improve the result.
    fn interval(&self) -> (f64, f64);
    /// Tests the triangles of leaf slots `start + l` for the bits `l` of `lanes`.
    fn leaf(&mut self, bvh: &Bvh, pre: &RayPre, start: usize, lanes: u32);
}

/// Nearest accepted hit along a ray (`LINE = false`: key `t`, `t ≥ lo`) or a line (`LINE =
/// true`: key `|t|`); ties by the lowest triangle id.
pub(super) struct Nearest<'a, const LINE: bool, F> {
    lo: f64,
    best_key: f64,
    best_tri: u32,
    pub(super) best: Option<Candidate>,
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
