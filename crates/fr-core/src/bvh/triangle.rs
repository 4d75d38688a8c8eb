//! Per-triangle tests: the closest point on a triangle (Voronoi regions, Ericson §5.1.5, with
//! an edge fallback for degenerate triangles), the watertight ray–triangle test (Woop, Benthin
//! and Wald 2013) and its conservative 8-lane `f32` prefilter over a leaf's packet.

use glam::DVec3;

use super::layout::{Packet, WIDTH};
use super::ray::{RayPre, U32};

/// Below this `sin²` of the corner angle a triangle is treated as degenerate (edges only).
const DEGENERATE_SIN2: f64 = 1e-20;

/// Closest point on segment `a b` to `p`: `(point, s)` with `point = a + s (b − a)`.
#[inline]
pub(super) fn closest_on_segment(p: DVec3, a: DVec3, b: DVec3) -> (DVec3, f64) {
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
pub(super) fn edge_fn(px: f64, py: f64, qx: f64, qy: f64) -> f64 {
    let p1 = qx * py;
    let p2 = qy * px;
    let d = p1 - p2;
    if d != 0.0 {
        return d;
    }
    // p1 == p2: the exact value is the difference of the products' rounding errors.
    qx.mul_add(py, -p1) - qy.mul_add(px, -p2)
}

impl RayPre {
    /// Watertight ray–triangle test: `(t, U, V, W, 1/(U+V+W))`, barycentrics `(U,V,W)/det`.
    #[inline(always)]
    pub(super) fn triangle(&self, tri: &[DVec3; 3]) -> Option<(f64, f64, f64, f64, f64)> {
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
    pub(super) fn candidates(&self, p: &Packet, count: usize) -> u32 {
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
}
