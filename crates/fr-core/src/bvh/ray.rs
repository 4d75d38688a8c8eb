//! Rays: the public [`Ray`] (an origin and a direction, travelling together) and its prepared
//! form [`RayPre`] for the casts: the watertight test's shear and the slab tests' constants,
//! and the ray–box slab test in `f32` (or `f64`) that the traversal prunes with.

use glam::DVec3;

use super::layout::{Node, WIDTH, f32_down, f32_up};

/// Unit roundoff of `f32`.
pub(super) const U32: f64 = 1.0 / 16_777_216.0;
/// Relative widening of ray–box parameter intervals (≥ 2γ₃ of Ize 2013).
const SLAB_WIDEN: f64 = 1e-15;

/// A ray or line `origin + t·dir`: `dir` need not be unit, `t` is in units of `dir`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Where `t = 0`.
    pub origin: DVec3,
    /// The direction (`t` is in its units).
    pub dir: DVec3,
}

impl Ray {
    /// The ray from `origin` along `dir`.
    pub const fn new(origin: DVec3, dir: DVec3) -> Ray {
        Ray { origin, dir }
    }

    /// The point at parameter `t`: `origin + t·dir`.
    pub fn at(&self, t: f64) -> DVec3 {
        self.origin + t * self.dir
    }

    /// Whether a cast along it can hit anything: a finite origin and a finite, non-zero direction.
    #[inline(always)]
    pub(super) fn castable(&self) -> bool {
        self.origin.is_finite() && self.dir.is_finite() && self.dir != DVec3::ZERO
    }
}

/// A ray prepared for the watertight test and the slab tests.
#[derive(Clone, Copy)]
pub(super) struct RayPre {
    pub(super) org: DVec3,
    /// Origin and inverse direction per axis, for the `f64` slab test.
    pub(super) o: [f64; 3],
    pub(super) inv: [f64; 3],
    /// Per axis: whether the ray enters that slab through the box's max side (`dir < 0`).
    pub(super) near_hi: [bool; 3],
    /// The `f32` slab test applies (see [`RayPre::slabs`]); else the `f64` one does.
    pub(super) fast: bool,
    /// `f32` slab test, per axis: `t = plane · inv32 − c`, with `c = cn` for the entry plane and
    /// `c = cf` for the exit plane.
    pub(super) inv32: [f32; 3],
    pub(super) cn: [f32; 3],
    pub(super) cf: [f32; 3],
    /// Triangle prefilter ([`RayPre::candidates`]): origin and shear in `f32`, and the bound
    /// `e` on the error of the sheared `f32` coordinates.
    pub(super) o32: [f32; 3],
    pub(super) sx32: f32,
    pub(super) sy32: f32,
    pub(super) e32: f32,
    pub(super) kx: usize,
    pub(super) ky: usize,
    pub(super) kz: usize,
    pub(super) sx: f64,
    pub(super) sy: f64,
    pub(super) sz: f64,
}

impl RayPre {
    /// `coord_max`: per axis, a bound on `|coordinate|` of every box the ray will be tested on.
    pub(super) fn new(ray: Ray, coord_max: [f64; 3]) -> RayPre {
        let (org, dir) = (ray.origin, ray.dir);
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
    pub(super) fn xf(&self, v: DVec3) -> (f64, f64, f64) {
        let d = (v - self.org).to_array();
        let z = d[self.kz];
        (d[self.kx] - self.sx * z, d[self.ky] - self.sy * z, self.sz * z)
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
    pub(super) fn slabs(&self, n: &Node, lower: f32, upper: f32) -> ([f32; WIDTH], [f32; WIDTH]) {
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
