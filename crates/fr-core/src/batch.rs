//! Running a batch of independent queries in parallel, in a cache-friendly order: Morton
//! (Z-order) sorting of the query points, blocks of gathered inputs, and an output buffer that
//! the blocks write at disjoint indices. Results land at their query's index, whatever the
//! order or the number of threads, so a batch answers exactly what one query at a time would.
//! Used by [`crate::bvh`] (closest points, casts) and [`crate::spatial`] (nearest points).

use glam::DVec3;
use rayon::prelude::*;

use crate::mesh::Aabb;

/// Batches at least this large run in Morton order of their query points.
pub(crate) const BATCH_SORT_MIN: usize = 2048;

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
