//! Triangle meshes.
//!
//! Positions and triangles are the geometry. Texture coordinates live in their own channel with
//! their *own* triangle indices (as OBJ `vt` does), so a UV seam never splits a position vertex:
//! `uv.triangles[f]` gives the UV corners of `triangles[f]`. UVs use the OBJ convention (v up);
//! the glTF reader and writer flip v.

use glam::{DVec2, DVec3};
use std::path::PathBuf;

use crate::topology::Edges;
use crate::{Error, Result};

/// Axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Smallest corner.
    pub min: DVec3,
    /// Largest corner.
    pub max: DVec3,
}

impl Aabb {
    /// The empty box (min = +inf, max = −inf); growing it by any point gives that point.
    pub const EMPTY: Aabb = Aabb { min: DVec3::INFINITY, max: DVec3::NEG_INFINITY };

    /// Box around `points` ([`Aabb::EMPTY`] when there are none).
    pub fn from_points<'a>(points: impl IntoIterator<Item = &'a DVec3>) -> Aabb {
        points.into_iter().fold(Aabb::EMPTY, |b, &p| b.grow(p))
    }

    /// The box grown to contain `p`.
    pub fn grow(self, p: DVec3) -> Aabb {
        Aabb { min: self.min.min(p), max: self.max.max(p) }
    }

    /// The box grown to contain `other`.
    pub fn union(self, other: Aabb) -> Aabb {
        Aabb { min: self.min.min(other.min), max: self.max.max(other.max) }
    }

    /// Edge lengths.
    pub fn size(&self) -> DVec3 {
        (self.max - self.min).max(DVec3::ZERO)
    }

    /// Length of the diagonal: the unit of every relative length in fr.
    pub fn diagonal(&self) -> f64 {
        self.size().length()
    }

    /// Centre point.
    pub fn center(&self) -> DVec3 {
        0.5 * (self.min + self.max)
    }
}

/// Where a mesh's base-colour texture comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum TextureRef {
    /// An image file (OBJ `map_Kd`, a glTF `uri`), resolved to a path.
    File(PathBuf),
    /// Encoded image bytes embedded in the file (a GLB buffer view).
    Embedded {
        /// MIME type, e.g. `image/png`.
        mime: String,
        /// The encoded image.
        bytes: Vec<u8>,
    },
}

/// Texture coordinates with their own triangle indices.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct UvChannel {
    /// Texture coordinates (OBJ convention: v up).
    pub coords: Vec<DVec2>,
    /// UV corner indices, one entry per mesh triangle.
    pub triangles: Vec<[u32; 3]>,
}

/// A triangle mesh.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<DVec3>,
    /// Triangles as indices into `positions`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Optional texture coordinates with their own indices.
    pub uv: Option<UvChannel>,
    /// Optional base-colour texture.
    pub texture: Option<TextureRef>,
}

impl Mesh {
    /// A mesh from positions and triangles, no UVs.
    pub fn new(positions: Vec<DVec3>, triangles: Vec<[u32; 3]>) -> Mesh {
        Mesh { positions, triangles, uv: None, texture: None }
    }

    /// Bounding box of the positions.
    pub fn bounds(&self) -> Aabb {
        Aabb::from_points(&self.positions)
    }

    /// The three corners of triangle `f`.
    #[inline]
    pub fn corners(&self, f: usize) -> [DVec3; 3] {
        let [a, b, c] = self.triangles[f];
        [self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]]
    }

    /// Area-weighted vertex normals (unit length; zero for vertices of degenerate triangles only).
    pub fn vertex_normals(&self) -> Vec<DVec3> {
        self.vertex_normals_at(&self.positions)
    }

    /// Vertex normals of this topology with the vertices at `positions` (one per vertex), e.g. a
    /// fit in progress, without building a mesh for it.
    pub fn vertex_normals_at(&self, positions: &[DVec3]) -> Vec<DVec3> {
        let mut n = vec![DVec3::ZERO; positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            let fnrm = (b - a).cross(c - a); // length = 2 × area
            for &i in t {
                n[i as usize] += fnrm;
            }
        }
        n.iter().map(|v| v.normalize_or_zero()).collect()
    }

    /// Unit face normals (zero for degenerate triangles).
    pub fn face_normals(&self) -> Vec<DVec3> {
        (0..self.triangles.len())
            .map(|f| {
                let [a, b, c] = self.corners(f);
                (b - a).cross(c - a).normalize_or_zero()
            })
            .collect()
    }

    /// Vertices on the mesh border: endpoints of edges used by exactly one triangle
    /// (edges used by three or more triangles, non-manifold, count as border too).
    pub fn border_vertices(&self) -> Vec<bool> {
        Edges::new(self.positions.len(), &self.triangles).border_vertices(self.positions.len())
    }

    /// Vertices of the outer border: the longest connected component of the border edges (see
    /// [`Mesh::border_vertices`]) — of a face scan its crop, as opposed to the eye and mouth
    /// openings and the holes inside it. All false without a border.
    pub fn outer_border_vertices(&self) -> Vec<bool> {
        // Border edges: those with other than two triangle sides on them, by (lower, higher) vertex.
        let border_edges: Vec<(u32, u32)> =
            Edges::new(self.positions.len(), &self.triangles).iter().filter(|e| e.faces.len() != 2).map(|e| (e.lo, e.hi)).collect();
        // Components of the border graph (union-find), each with its length.
        let mut parent: Vec<u32> = (0..self.positions.len() as u32).collect();
        fn root(parent: &mut [u32], mut v: u32) -> u32 {
            while parent[v as usize] != v {
                parent[v as usize] = parent[parent[v as usize] as usize];
                v = parent[v as usize];
            }
            v
        }
        for &(a, b) in &border_edges {
            let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
            if ra != rb {
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
        let mut length = std::collections::BTreeMap::new();
        for &(a, b) in &border_edges {
            *length.entry(root(&mut parent, a)).or_insert(0.0) += self.positions[a as usize].distance(self.positions[b as usize]);
        }
        let mut outer = vec![false; self.positions.len()];
        let Some((&longest, _)) = length.iter().max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0))) else { return outer };
        for &(a, b) in &border_edges {
            if root(&mut parent, a) == longest {
                outer[a as usize] = true;
                outer[b as usize] = true;
            }
        }
        outer
    }

    /// Vertex adjacency (sorted, deduplicated neighbour lists).
    pub fn vertex_neighbors(&self) -> Vec<Vec<u32>> {
        Edges::new(self.positions.len(), &self.triangles).vertex_neighbors(self.positions.len())
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|f| {
                let [a, b, c] = self.corners(f);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum()
    }

    /// The same mesh with positions replaced (same topology, UVs and texture).
    pub fn with_positions(&self, positions: Vec<DVec3>) -> Mesh {
        assert_eq!(positions.len(), self.positions.len(), "with_positions: vertex count must not change");
        Mesh { positions, ..self.clone() }
    }

    /// Checks that the mesh can be used: at least one triangle, finite coordinates, indices in
    /// range, a UV channel consistent with the triangles. `what` names the mesh in the error.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.positions.is_empty() {
            return Err(Error::mesh(what, "no vertices"));
        }
        if self.triangles.is_empty() {
            return Err(Error::mesh(what, "no triangles"));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::mesh(what, format!("vertex {i} has a non-finite coordinate {:?}", self.positions[i].to_array())));
        }
        let n = self.positions.len() as u64;
        for (f, t) in self.triangles.iter().enumerate() {
            if let Some(&i) = t.iter().find(|&&i| i as u64 >= n) {
                return Err(Error::mesh(what, format!("triangle {f} uses vertex {i}, but there are only {n} vertices")));
            }
        }
        if let Some(uv) = &self.uv {
            if uv.triangles.len() != self.triangles.len() {
                return Err(Error::mesh(what, format!("{} UV triangles for {} triangles", uv.triangles.len(), self.triangles.len())));
            }
            let m = uv.coords.len() as u64;
            for (f, t) in uv.triangles.iter().enumerate() {
                if let Some(&i) = t.iter().find(|&&i| i as u64 >= m) {
                    return Err(Error::mesh(what, format!("triangle {f} uses texture coordinate {i}, but there are only {m}")));
                }
            }
            if let Some(i) = uv.coords.iter().position(|p| !p.is_finite()) {
                return Err(Error::mesh(what, format!("texture coordinate {i} is not finite")));
            }
        }
        let b = self.bounds();
        if !(b.diagonal() > 0.0) {
            return Err(Error::mesh(what, "all vertices coincide (zero-size bounding box)"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> Mesh {
        Mesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z], vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    }

    /// A 6×6 grid of quads with the middle 2×2 quads cut out: an outer border and one hole.
    fn grid_with_hole() -> Mesh {
        let n = 7u32;
        let positions = (0..n * n).map(|i| DVec3::new((i % n) as f64, (i / n) as f64, 0.0)).collect();
        let mut triangles = Vec::new();
        for y in 0..n - 1 {
            for x in 0..n - 1 {
                if (2..4).contains(&x) && (2..4).contains(&y) {
                    continue;
                }
                let v = y * n + x;
                triangles.push([v, v + 1, v + n + 1]);
                triangles.push([v, v + n + 1, v + n]);
            }
        }
        Mesh::new(positions, triangles)
    }

    #[test]
    fn the_outer_border_is_the_longest_border_loop() {
        let m = grid_with_hole();
        let (all, outer) = (m.border_vertices(), m.outer_border_vertices());
        let on_edge = |v: usize| v.is_multiple_of(7) || v % 7 == 6 || v / 7 == 0 || v / 7 == 6;
        for v in 0..49 {
            assert_eq!(outer[v], on_edge(v), "vertex {v}");
            // The hole's 8 rim vertices are border vertices, not outer ones.
            let rim = (2..=4).contains(&(v % 7)) && (2..=4).contains(&(v / 7)) && v != 24;
            assert_eq!(all[v], on_edge(v) || rim, "vertex {v}");
        }
        assert!(tetra().outer_border_vertices().iter().all(|&b| !b));
    }

    #[test]
    fn closed_tetra_has_no_border_and_outward_normals() {
        let m = tetra();
        assert!(m.border_vertices().iter().all(|&b| !b));
        let n = m.vertex_normals();
        // Vertex 0 at the origin: its normal points away from the centroid (into −x −y −z).
        assert!(n[0].dot(DVec3::ONE) < 0.0);
        assert!((m.area() - (1.5 + 0.5 * 3f64.sqrt())).abs() < 1e-12);
    }

    #[test]
    fn open_triangle_is_all_border() {
        let m = Mesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2]]);
        assert_eq!(m.border_vertices(), vec![true, true, true]);
        assert_eq!(m.vertex_neighbors()[0], vec![1, 2]);
    }

    #[test]
    fn validate_names_the_problem() {
        let mut m = tetra();
        m.positions[2].y = f64::NAN;
        let e = m.validate("scan.obj").unwrap_err().to_string();
        assert!(e.contains("scan.obj") && e.contains("vertex 2"), "{e}");
        let mut m = tetra();
        m.triangles[1][2] = 9;
        assert!(m.validate("x").unwrap_err().to_string().contains("vertex 9"));
        assert!(Mesh::default().validate("empty.obj").unwrap_err().to_string().contains("no vertices"));
    }
}
