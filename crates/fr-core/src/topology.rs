//! Mesh adjacency: the undirected edges of a triangle list, each with the triangles that use
//! it (in triangle order), and each triangle side's edge. The one adjacency structure of
//! fr-core: the mesh's border and vertex neighbours ([`crate::Mesh::border_vertices`],
//! [`crate::Mesh::vertex_neighbors`]), scan cleaning ([`crate::clean`]: non-manifold edges,
//! orientation, border loops), region loops ([`crate::animation`]) and the region tool
//! (`examples/ict_regions.rs`) all read it. Built without hashing: a counting sort of the
//! triangle sides by their lower vertex, then a sort of each bucket, so the edges come out in
//! `(lo, hi)` order whatever the thread count.

use rayon::prelude::*;

/// One undirected edge `lo ≤ hi` and the triangles using it, in triangle order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge<'a> {
    /// The lower vertex id.
    pub lo: u32,
    /// The higher vertex id.
    pub hi: u32,
    /// The triangles with a side on this edge (either direction), in increasing order; a
    /// triangle with two sides on it (degenerate) appears twice.
    pub faces: &'a [u32],
}

/// The undirected edges of a triangle list, sorted by `(lo, hi)`, each with the triangles using
/// it in triangle order; and, for each triangle side `k` (the edge `t[k] → t[k+1]`), its edge id.
#[derive(Debug, Clone, Default)]
pub struct Edges {
    /// `(lo, hi)` of each edge.
    ends: Vec<(u32, u32)>,
    /// Edge `e`'s triangles: `faces[start[e]..start[e + 1]]`.
    start: Vec<u32>,
    faces: Vec<u32>,
    /// Edge id of each triangle side.
    side: Vec<[u32; 3]>,
    /// The edges whose lower vertex is `v`: ids `first[v]..first[v + 1]`.
    first: Vec<u32>,
}

impl Edges {
    /// The edges of `triangles` over vertices `0..n`. Panics if an index is `n` or more.
    pub fn new(n: usize, triangles: &[[u32; 3]]) -> Edges {
        // Sides bucketed by their lower vertex (in triangle order), then each bucket sorted by
        // (higher vertex, triangle): the order of a sort by (lo, hi, triangle).
        let sides = triangles.iter().enumerate().flat_map(|(f, t)| (0..3).map(move |k| (t[k].min(t[(k + 1) % 3]), (3 * f + k) as u32)));
        let buckets = Buckets::new(n, sides);
        let other = |s: u32| {
            let (f, k) = (s as usize / 3, s as usize % 3);
            let t = triangles[f];
            t[k].max(t[(k + 1) % 3])
        };
        let mut sorted: Vec<(u32, u32)> = buckets.items.par_iter().with_min_len(4096).map(|&s| (other(s), s)).collect();
        buckets.sort_each(&mut sorted);
        let mut ends = Vec::with_capacity(triangles.len() * 3 / 2 + 16);
        let mut start = Vec::with_capacity(triangles.len() * 3 / 2 + 17);
        let mut faces = Vec::with_capacity(triangles.len() * 3);
        let mut side = vec![[0u32; 3]; triangles.len()];
        let mut first = Vec::with_capacity(n + 1);
        for lo in 0..n {
            first.push(ends.len() as u32);
            let v = &sorted[buckets.range(lo)];
            for (i, &(hi, s)) in v.iter().enumerate() {
                if i == 0 || v[i - 1].0 != hi {
                    ends.push((lo as u32, hi));
                    start.push(faces.len() as u32);
                }
                faces.push(s / 3);
                side[s as usize / 3][s as usize % 3] = ends.len() as u32 - 1;
            }
        }
        start.push(faces.len() as u32);
        first.push(ends.len() as u32);
        Edges { ends, start, faces, side, first }
    }

    /// Number of edges.
    pub fn len(&self) -> usize {
        self.ends.len()
    }

    /// True when there are no edges (no triangles).
    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    /// Edge `e`. Panics if `e` is out of range.
    pub fn get(&self, e: u32) -> Edge<'_> {
        let (lo, hi) = self.ends[e as usize];
        Edge { lo, hi, faces: &self.faces[self.start[e as usize] as usize..self.start[e as usize + 1] as usize] }
    }

    /// Every edge, in `(lo, hi)` order.
    pub fn iter(&self) -> impl Iterator<Item = Edge<'_>> + '_ {
        (0..self.ends.len() as u32).map(|e| self.get(e))
    }

    /// The edge id of side `k` (`t[k] → t[k+1]`) of triangle `f`.
    pub fn side(&self, f: usize, k: usize) -> u32 {
        self.side[f][k]
    }

    /// The id of the undirected edge between `a` and `b`, if the triangles have one.
    pub fn find(&self, a: u32, b: u32) -> Option<u32> {
        let (lo, hi) = (a.min(b), a.max(b));
        let range = *self.first.get(lo as usize)? as usize..*self.first.get(lo as usize + 1)? as usize;
        self.ends[range.clone()].binary_search(&(lo, hi)).ok().map(|i| (range.start + i) as u32)
    }

    /// The triangles whose own winding runs along `a → b` (half-edge `a → b`), in increasing
    /// order; `triangles` must be the list the edges were built from.
    pub fn faces_along<'a>(&'a self, triangles: &'a [[u32; 3]], a: u32, b: u32) -> impl Iterator<Item = u32> + 'a {
        let faces = self.find(a, b).map_or(&[][..], |e| self.get(e).faces);
        let mut last = None;
        faces.iter().copied().filter(move |&f| {
            // A degenerate triangle listed twice on the edge counts once.
            let new = last != Some(f);
            last = Some(f);
            new && runs(&triangles[f as usize], a, b)
        })
    }

    /// Vertices on an edge that is not used by exactly two triangles (border edges, and
    /// non-manifold edges used by three or more), as a flag per vertex `0..n`.
    pub fn border_vertices(&self, n: usize) -> Vec<bool> {
        let mut border = vec![false; n];
        for e in self.iter().filter(|e| e.faces.len() != 2) {
            border[e.lo as usize] = true;
            border[e.hi as usize] = true;
        }
        border
    }

    /// Vertex adjacency over vertices `0..n`: each vertex's neighbours along an edge, sorted
    /// and distinct.
    pub fn vertex_neighbors(&self, n: usize) -> Vec<Vec<u32>> {
        let mut nb = vec![Vec::new(); n];
        // Edges in (lo, hi) order: each list gets its lower neighbours in increasing order,
        // then its higher ones in increasing order.
        for &(lo, hi) in &self.ends {
            nb[lo as usize].push(hi);
            if hi != lo {
                nb[hi as usize].push(lo);
            }
        }
        nb
    }
}

/// True when triangle `t` runs along the edge a → b (in its own winding).
pub fn runs(t: &[u32; 3], a: u32, b: u32) -> bool {
    (0..3).any(|k| t[k] == a && t[(k + 1) % 3] == b)
}

/// Items grouped by a vertex id (a counting sort, stable: each bucket keeps the input order).
pub(crate) struct Buckets {
    start: Vec<u32>,
    /// The items, bucket after bucket.
    pub(crate) items: Vec<u32>,
}

impl Buckets {
    /// `pairs`: (bucket in 0..n, item).
    pub(crate) fn new(n: usize, pairs: impl Iterator<Item = (u32, u32)> + Clone) -> Buckets {
        let mut start = vec![0u32; n + 1];
        for (b, _) in pairs.clone() {
            start[b as usize + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut fill = start.clone();
        let mut items = vec![0u32; start[n] as usize];
        for (b, x) in pairs {
            items[fill[b as usize] as usize] = x;
            fill[b as usize] += 1;
        }
        Buckets { start, items }
    }

    /// Bucket `b`'s part of `items`.
    pub(crate) fn range(&self, b: usize) -> std::ops::Range<usize> {
        self.start[b] as usize..self.start[b + 1] as usize
    }

    /// Sorts each bucket's part of `values` (one value per item, in item order).
    pub(crate) fn sort_each<T: Ord + Send>(&self, values: &mut [T]) {
        for b in 0..self.start.len() - 1 {
            values[self.range(b)].sort_unstable();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two triangles sharing edge 1–2, and a degenerate one with two sides on edge 0–3.
    fn quad() -> Vec<[u32; 3]> {
        vec![[0, 1, 2], [2, 1, 3], [3, 3, 0]]
    }

    #[test]
    fn edges_sorted_with_their_triangles() {
        let t = quad();
        let e = Edges::new(4, &t);
        let all: Vec<(u32, u32, Vec<u32>)> = e.iter().map(|e| (e.lo, e.hi, e.faces.to_vec())).collect();
        assert_eq!(all, vec![(0, 1, vec![0]), (0, 2, vec![0]), (0, 3, vec![2, 2]), (1, 2, vec![0, 1]), (1, 3, vec![1]), (2, 3, vec![1]), (3, 3, vec![2])]);
        assert_eq!(e.get(e.side(1, 0)), Edge { lo: 1, hi: 2, faces: &[0, 1] });
        assert_eq!(e.find(2, 1), Some(3));
        assert_eq!(e.find(0, 0), None);
        assert_eq!(e.find(7, 1), None);
    }

    #[test]
    fn half_edges_border_and_neighbours() {
        let t = quad();
        let e = Edges::new(4, &t);
        assert_eq!(e.faces_along(&t, 1, 2).collect::<Vec<_>>(), vec![0]);
        assert_eq!(e.faces_along(&t, 2, 1).collect::<Vec<_>>(), vec![1]);
        assert_eq!(e.faces_along(&t, 3, 3).collect::<Vec<_>>(), vec![2]);
        assert_eq!(e.faces_along(&t, 0, 3).collect::<Vec<_>>(), vec![2]);
        assert_eq!(e.faces_along(&t, 1, 0).count(), 0);
        // Edges 0–3 (two sides of the degenerate triangle) and 1–2 are used twice; the rest once.
        assert_eq!(e.border_vertices(5), vec![true, true, true, true, false]);
        assert_eq!(e.vertex_neighbors(4), vec![vec![1, 2, 3], vec![0, 2, 3], vec![0, 1, 3], vec![0, 1, 2, 3]]);
    }
}
