//! Gated closest-point correspondences on a target surface, shared by the shape-basis fit and
//! the dense refinement: a point x with normal n pairs with its closest point q on the target
//! when ‖q − x‖ is within the gate, the target triangle's normal agrees with n, and (optionally)
//! the triangle does not touch the target's border (so holes and cropped edges do not drag the
//! face).

use glam::DVec3;

use crate::Mesh;
use crate::bvh::Bvh;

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
    let Some(h) = target.bvh.closest_point(x, gates.distance_abs) else { return Pair::Far };
    if n.dot(target.face_normals[h.triangle as usize]) < gates.cos_min {
        return Pair::Normal;
    }
    if gates.reject_border && touches_border(target, h.triangle) {
        return Pair::Border;
    }
    Pair::Accepted { point: h.point, distance: h.distance, triangle: h.triangle }
}

/// Does target triangle `t` have a border vertex?
pub fn touches_border(target: &SurfaceTarget, t: u32) -> bool {
    target.mesh.triangles[t as usize].iter().any(|&v| target.border[v as usize])
}
