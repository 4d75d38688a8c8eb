//! Gated closest-point correspondences on a target surface, shared by the shape-basis fit and
//! the dense refinement: a point x with normal n pairs with its closest point q on the target
//! when ‖q − x‖ is within the gate, the target triangle's normal agrees with n, and (optionally)
//! the triangle does not touch the target's border (so holes and cropped edges do not drag the
//! face).

use glam::DVec3;

use crate::Mesh;
use crate::bvh::{Bvh, ClosestPoint};

/// The target side of a surface fit: the mesh with what its queries need, built once.
pub struct SurfaceTarget<'a> {
    /// The target mesh.
    pub mesh: &'a Mesh,
    /// BVH over its triangles.
    pub bvh: &'a Bvh,
    /// Its unit face normals.
    pub face_normals: &'a [DVec3],
    /// Its border vertices.
    pub border: &'a [bool],
}

/// A correspondence, or why there is none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pair {
    /// Accepted: the closest point, its distance, its triangle.
    Accepted { point: DVec3, distance: f64, triangle: u32 },
    /// No target point within the gate.
    Far,
    /// The closest point's triangle faces another way.
    Normal,
    /// The closest point's triangle touches the target's border.
    Border,
}

/// The gates of [`pair`].
#[derive(Debug, Clone, Copy)]
pub struct Gates {
    /// Largest distance (target units).
    pub distance_abs: f64,
    /// Smallest cosine between the point's normal and the target triangle's.
    pub cos_min: f64,
    /// Reject triangles touching the border.
    pub reject_border: bool,
}

/// Pairs `x` (normal `n`) with its closest target point, gated (module docs).
pub fn pair(x: DVec3, n: DVec3, target: &SurfaceTarget, gates: &Gates) -> Pair {
    gated(x, n, target, gates, |t, h| touches_border(t, h.triangle))
}

/// The gates of [`pair`] with the border test `on_border` (run when `gates.reject_border`).
fn gated(x: DVec3, n: DVec3, target: &SurfaceTarget, gates: &Gates, on_border: impl Fn(&SurfaceTarget, &ClosestPoint) -> bool) -> Pair {
    let Some(h) = target.bvh.closest_point(x, gates.distance_abs) else { return Pair::Far };
    if n.dot(target.face_normals[h.triangle as usize]) < gates.cos_min {
        return Pair::Normal;
    }
    if gates.reject_border && on_border(target, &h) {
        return Pair::Border;
    }
    Pair::Accepted { point: h.point, distance: h.distance, triangle: h.triangle }
}

/// [`pair`] with a narrower border test: with `gates.reject_border` the pair is refused only
/// when its closest point lies on the target's border itself — every corner of the triangle
/// that carries it (barycentric weight above 1e-9) is a border vertex, i.e. it is a border
/// vertex or on an edge between two — rather than anywhere on a triangle that touches the
/// border. A point beyond a hole or a cropped edge has its closest point on the border (the
/// clamp) and is still refused; a point above the inside of a border triangle pairs.
pub fn pair_off_border(x: DVec3, n: DVec3, target: &SurfaceTarget, gates: &Gates) -> Pair {
    gated(x, n, target, gates, |t, h| foot_on_border(t, h.triangle, h.barycentric))
}

/// Does the point of target triangle `t` at barycentric `b` lie on the border (every corner
/// carrying it — weight above 1e-9 — a border vertex)?
pub fn foot_on_border(target: &SurfaceTarget, t: u32, b: DVec3) -> bool {
    let corners = target.mesh.triangles[t as usize];
    corners.iter().zip(b.to_array()).all(|(&v, w)| w <= 1e-9 || target.border[v as usize])
}

/// Does target triangle `t` have a border vertex?
pub fn touches_border(target: &SurfaceTarget, t: u32) -> bool {
    target.mesh.triangles[t as usize].iter().any(|&v| target.border[v as usize])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The square (0,0)-(2,0)-(2,2)-(0,2) as four triangles around its centre (vertex 4), with
    /// the border flags given.
    fn square(border: [bool; 5]) -> (Mesh, Bvh, Vec<DVec3>, Vec<bool>) {
        let p = vec![DVec3::new(0.0, 0.0, 0.0), DVec3::new(2.0, 0.0, 0.0), DVec3::new(2.0, 2.0, 0.0), DVec3::new(0.0, 2.0, 0.0), DVec3::new(1.0, 1.0, 0.0)];
        let m = Mesh::new(p, vec![[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]);
        let bvh = Bvh::from_mesh(&m);
        let n = m.face_normals();
        (m, bvh, n, border.to_vec())
    }

    #[test]
    fn off_border_refuses_only_feet_on_the_border() {
        let (m, bvh, fnorm, border) = square([true, true, true, true, false]);
        let t = SurfaceTarget { mesh: &m, bvh: &bvh, face_normals: &fnorm, border: &border };
        let g = Gates { distance_abs: 1.0, cos_min: 0.5, reject_border: true };
        let up = DVec3::Z;
        // Above the inside of triangle 0 (it touches the border): `pair` refuses, the foot test accepts.
        let inside = DVec3::new(1.0, 0.5, 0.3);
        assert_eq!(pair(inside, up, &t, &g), Pair::Border);
        match pair_off_border(inside, up, &t, &g) {
            Pair::Accepted { point, distance, .. } => {
                assert!(point.distance(DVec3::new(1.0, 0.5, 0.0)) < 1e-12);
                assert!((distance - 0.3).abs() < 1e-12);
            }
            p => panic!("expected a pair, got {p:?}"),
        }
        // Beyond the edge 0–1 (y < 0): the foot is clamped onto the border edge → refused.
        assert_eq!(pair_off_border(DVec3::new(1.0, -0.2, 0.1), up, &t, &g), Pair::Border);
        // Beyond the corner 0: the foot is the border vertex → refused.
        assert_eq!(pair_off_border(DVec3::new(-0.2, -0.2, 0.1), up, &t, &g), Pair::Border);
        // The edge 0–4 runs to the interior vertex 4: a foot on it is not on the border.
        assert!(matches!(pair_off_border(DVec3::new(0.5, 0.5, 0.2), up, &t, &g), Pair::Accepted { .. }));
        // Without the border gate both accept; the normal and distance gates still apply.
        let open = Gates { reject_border: false, ..g };
        assert!(matches!(pair_off_border(DVec3::new(1.0, -0.2, 0.1), up, &t, &open), Pair::Accepted { .. }));
        assert_eq!(pair_off_border(inside, DVec3::X, &t, &g), Pair::Normal);
        assert_eq!(pair_off_border(DVec3::new(1.0, 0.5, 3.0), up, &t, &g), Pair::Far);
    }
}
