//! Cleaning a scanned target before registration: the degenerate geometry real scans have.
//!
//! Steps, in order (each counted in [`CleanReport`]):
//! 1. **Merge duplicate vertices**: vertices closer than `merge_distance · D` (D = the bounding-box
//!    diagonal) are one vertex; the lowest index of a cluster is kept, so the result does not
//!    depend on thread counts or hash order.
//! 2. **Drop degenerate triangles**: triangles that repeat a vertex (after merging), repeat
//!    another triangle's three vertices, or whose quality
//!    q = 4√3 · area / (‖e₀‖² + ‖e₁‖² + ‖e₂‖²)   (1 for an equilateral triangle, 0 for a flat one)
//!    is below `min_quality` (zero-area and sliver triangles).
//! 3. **Drop small pieces**: connected pieces (triangles sharing a vertex) whose area is below
//!    `min_piece_area_fraction` of the largest piece's area (floating scan noise), and the
//!    vertices no kept triangle uses (stray points).
//! 4. **Orient consistently**: in each piece, triangles are flipped to agree with their
//!    neighbours across manifold edges (breadth first from the piece's first triangle; the
//!    orientation of the majority wins), so normals are not flipped patch by patch.
//! 5. **Report** what remains that cannot be repaired here: non-manifold edges (used by three or
//!    more triangles), border loops and holes (every loop but a piece's outer edge: its longest
//!    loop when that is at least as long as the piece's bounding-box diagonal).
//!
//! The UV channel and the texture travel with the triangles. Vertex ids change (merged and
//! dropped vertices); [`Cleaned::vertex_map`] gives each input vertex's new id.

use std::collections::VecDeque;

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::spatial::PointTree;
use crate::topology::{Buckets, Edges, runs};
use crate::{Error, Mesh, Result, UvChannel};

/// Parameters of [`clean`].
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CleanParams {
    /// Run the cleaning at all. Default true.
    pub enabled: bool,
    /// Vertices closer than this (relative to the bounding-box diagonal) are merged; 0 merges
    /// only bit-identical positions. In [0, 1]. Default 1e-7.
    pub merge_distance: f64,
    /// Triangles of quality q (see the module doc; 1 = equilateral) below this are dropped as
    /// zero-area or sliver triangles. Default 1e-3 (a triangle about 2000 times longer than high).
    pub min_quality: f64,
    /// Connected pieces with less area than this fraction of the largest piece are dropped as
    /// noise. Default 0.01.
    pub min_piece_area_fraction: f64,
    /// Make triangle orientation consistent within each piece. Default true.
    pub orient: bool,
}

impl Default for CleanParams {
    fn default() -> Self {
        CleanParams { enabled: true, merge_distance: 1e-7, min_quality: 1e-3, min_piece_area_fraction: 0.01, orient: true }
    }
}

/// What [`clean`] did and found.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CleanReport {
    /// False when cleaning was disabled (then every count is 0 and the mesh is unchanged).
    pub enabled: bool,
    /// Input vertex count.
    pub input_vertices: usize,
    /// Input triangle count.
    pub input_triangles: usize,
    /// Vertices merged into another (duplicates).
    pub merged_vertices: usize,
    /// Triangles dropped because they repeat a vertex (after merging).
    pub repeated_vertex_triangles: usize,
    /// Triangles dropped because another triangle has the same three vertices.
    pub duplicate_triangles: usize,
    /// Triangles dropped for zero area (q = 0).
    pub zero_area_triangles: usize,
    /// Triangles dropped as slivers (0 < q < `min_quality`).
    pub sliver_triangles: usize,
    /// Connected pieces before dropping small ones.
    pub pieces: usize,
    /// Pieces dropped as noise.
    pub dropped_pieces: usize,
    /// Triangles in the dropped pieces.
    pub dropped_piece_triangles: usize,
    /// Vertices no kept triangle uses (stray points, dropped pieces), removed.
    pub unreferenced_vertices: usize,
    /// Triangles flipped to agree with their neighbours.
    pub flipped_triangles: usize,
    /// Edges used by three or more triangles in the result (left as they are; the pipeline
    /// treats their vertices as border).
    pub non_manifold_edges: usize,
    /// Closed border loops in the result.
    pub border_loops: usize,
    /// Border loops that are holes: every loop but each piece's outer edge (its longest loop,
    /// when at least as long as the piece's bounding-box diagonal; a closed scan has none).
    pub holes: usize,
    /// Output vertex count.
    pub output_vertices: usize,
    /// Output triangle count.
    pub output_triangles: usize,
}

impl CleanReport {
    /// True when the cleaning changed the mesh.
    pub fn changed(&self) -> bool {
        self.input_vertices != self.output_vertices || self.input_triangles != self.output_triangles || self.flipped_triangles > 0
    }
}

/// The cleaned mesh and what was done.
#[derive(Debug, Clone)]
pub struct Cleaned {
    /// The cleaned mesh.
    pub mesh: Mesh,
    /// For each input vertex, its id in the cleaned mesh (`None`: dropped).
    pub vertex_map: Vec<Option<u32>>,
    /// What was done.
    pub report: CleanReport,
}

/// Triangle quality 4√3 · area / Σ‖e‖² (1 equilateral, 0 flat); 0 for a triangle of zero size.
pub fn triangle_quality(a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let area = 0.5 * (b - a).cross(c - a).length();
    let s = (b - a).length_squared() + (c - b).length_squared() + (a - c).length_squared();
    if s > 0.0 && area.is_finite() { 4.0 * 3f64.sqrt() * area / s } else { 0.0 }
}

/// Cleans `mesh` (see the module doc). `what` names the mesh in errors: an error is returned
/// only when nothing usable is left (every triangle degenerate).
pub fn clean(mesh: &Mesh, params: &CleanParams, what: &str) -> Result<Cleaned> {
    let n = mesh.positions.len();
    let mut report = CleanReport { enabled: params.enabled, input_vertices: n, input_triangles: mesh.triangles.len(), ..Default::default() };
    if !params.enabled {
        report.output_vertices = n;
        report.output_triangles = mesh.triangles.len();
        return Ok(Cleaned { mesh: mesh.clone(), vertex_map: (0..n as u32).map(Some).collect(), report });
    }
    check_params(params)?;
    mesh.validate(what)?;
    // 1. Merge duplicate vertices.
    let rep = representatives(mesh, params.merge_distance.max(0.0) * mesh.bounds().diagonal());
    report.merged_vertices = rep.iter().enumerate().filter(|&(i, &r)| r != i as u32).count();
    // 2. Degenerate and duplicate triangles.
    let good = good_triangles(mesh, &rep, params.min_quality, &mut report);
    if good.tris.is_empty() {
        return Err(Error::mesh(what, format!("every one of its {} triangles is degenerate (zero area, sliver or repeated vertex)", mesh.triangles.len())));
    }
    // 3. Pieces: small ones dropped as noise.
    let pieces = Pieces::of(n, &good.tris, &mesh.positions);
    report.pieces = pieces.area.len();
    let kept = pieces.keep_large(good, params.min_piece_area_fraction, &mut report);
    // Unused vertices dropped.
    let compact = Compacted::new(mesh, &rep, &kept);
    report.unreferenced_vertices = compact.unreferenced;
    let Compacted { positions, mut triangles, mut uv, vertex_map, .. } = compact;
    // 4. Orientation, 5. edge statistics.
    let edges = Edges::new(positions.len(), &triangles);
    if params.orient {
        report.flipped_triangles = orient(&mut triangles, uv.as_mut(), &edges, &kept.piece, pieces.area.len());
    }
    report.non_manifold_edges = edges.iter().filter(|e| e.faces.len() > 2).count();
    (report.border_loops, report.holes) = border_loops(&positions, &triangles, &edges, &kept.piece, pieces.area.len());
    report.output_vertices = positions.len();
    report.output_triangles = triangles.len();
    let out = Mesh { positions, triangles, uv, texture: mesh.texture.clone() };
    out.validate(what)?;
    Ok(Cleaned { mesh: out, vertex_map, report })
}

/// The parameters' ranges.
fn check_params(params: &CleanParams) -> Result<()> {
    let ok = |x: f64, hi: f64| x.is_finite() && (0.0..=hi).contains(&x);
    if !(ok(params.merge_distance, 1.0) && ok(params.min_quality, 1.0) && ok(params.min_piece_area_fraction, 1.0)) {
        return Err(Error::input(
            "clean parameters",
            format!(
                "merge_distance {}, min_quality {} and min_piece_area_fraction {} must each be in [0, 1]",
                params.merge_distance, params.min_quality, params.min_piece_area_fraction
            ),
        ));
    }
    Ok(())
}

/// Merge: each vertex → the lowest index within `radius` (representatives only); with a zero
/// radius, the lowest index with a bit-identical position. The radius queries run in parallel;
/// the assignment runs in index order, as if sequential.
fn representatives(mesh: &Mesh, radius: f64) -> Vec<u32> {
    let n = mesh.positions.len();
    let mut rep: Vec<u32> = (0..n as u32).collect();
    if radius > 0.0 {
        let tree = PointTree::new(&mesh.positions);
        let close: Vec<(u32, Vec<u32>)> = (0..n)
            .into_par_iter()
            .with_min_len(1024)
            .filter_map(|i| {
                let mut js: Vec<u32> = tree.within(mesh.positions[i], radius).into_iter().filter(|&j| j as usize > i).collect();
                if js.is_empty() {
                    None
                } else {
                    js.sort_unstable();
                    Some((i as u32, js))
                }
            })
            .collect();
        for (i, js) in close {
            if rep[i as usize] != i {
                continue;
            }
            for j in js {
                if rep[j as usize] == j {
                    rep[j as usize] = i;
                }
            }
        }
    } else {
        // Bit-identical positions (−0 = +0): sort the keys, the lowest index of each run is kept.
        let key = |p: &DVec3| p.to_array().map(|x| if x == 0.0 { 0 } else { x.to_bits() });
        let mut order: Vec<([u64; 3], u32)> = mesh.positions.par_iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
        order.par_sort_unstable();
        for run in order.chunk_by(|a, b| a.0 == b.0) {
            for &(_, i) in run {
                rep[i as usize] = run[0].1;
            }
        }
    }
    rep
}

/// Triangle classes of [`good_triangles`].
const REPEATED: u8 = 1;
const ZERO_AREA: u8 = 2;
const SLIVER: u8 = 3;
const DUPLICATE: u8 = 4;

/// Triangles kept so far: their input indices and their corners (representatives, or pieces'
/// vertex ids), in input order; after [`Pieces::keep_large`], also each one's piece.
struct KeptTriangles {
    faces: Vec<usize>,
    tris: Vec<[u32; 3]>,
    piece: Vec<usize>,
}

/// The triangles that neither repeat a vertex (after merging to `rep`), nor have zero area or
/// quality below `min_quality`, nor repeat an earlier triangle's vertex set; the counts of each
/// kind dropped go to `report`.
fn good_triangles(mesh: &Mesh, rep: &[u32], min_quality: f64, report: &mut CleanReport) -> KeptTriangles {
    let mut class = triangle_classes(mesh, rep, min_quality);
    mark_duplicates(mesh, rep, &mut class);
    let mut kept = KeptTriangles { faces: Vec::with_capacity(mesh.triangles.len()), tris: Vec::with_capacity(mesh.triangles.len()), piece: Vec::new() };
    for (f, t) in mesh.triangles.iter().enumerate() {
        match class[f] {
            REPEATED => report.repeated_vertex_triangles += 1,
            ZERO_AREA => report.zero_area_triangles += 1,
            SLIVER => report.sliver_triangles += 1,
            DUPLICATE => report.duplicate_triangles += 1,
            _ => {
                kept.faces.push(f);
                kept.tris.push(t.map(|i| rep[i as usize]));
            }
        }
    }
    kept
}

/// Each triangle's class (0 good, [`REPEATED`], [`ZERO_AREA`], [`SLIVER`]), in parallel.
fn triangle_classes(mesh: &Mesh, rep: &[u32], min_quality: f64) -> Vec<u8> {
    mesh.triangles
        .par_iter()
        .with_min_len(4096)
        .map(|t| {
            let t = t.map(|i| rep[i as usize]);
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return REPEATED;
            }
            let q = triangle_quality(mesh.positions[t[0] as usize], mesh.positions[t[1] as usize], mesh.positions[t[2] as usize]);
            if q <= 0.0 {
                ZERO_AREA
            } else if q < min_quality {
                SLIVER
            } else {
                0
            }
        })
        .collect()
}

/// Of the good triangles (class 0), the lowest-numbered of each vertex set is kept and the
/// others are marked [`DUPLICATE`]: sorted vertex sets, bucketed by their lowest vertex (a
/// counting sort), each bucket sorted by (middle, highest, triangle).
fn mark_duplicates(mesh: &Mesh, rep: &[u32], class: &mut [u8]) {
    let n = mesh.positions.len();
    let sorted_key = |f: usize| {
        let mut k = mesh.triangles[f].map(|i| rep[i as usize]);
        k.sort_unstable();
        k
    };
    let candidates = (0..mesh.triangles.len()).filter(|&f| class[f] == 0);
    let buckets = Buckets::new(n, candidates.map(|f| (sorted_key(f)[0], f as u32)));
    let mut keyed: Vec<(u32, u32, u32)> = buckets
        .items
        .par_iter()
        .with_min_len(4096)
        .map(|&f| {
            let k = sorted_key(f as usize);
            (k[1], k[2], f)
        })
        .collect();
    buckets.sort_each(&mut keyed);
    let mut dups = Vec::new();
    for b in 0..n {
        let r = buckets.range(b);
        for w in keyed[r].windows(2) {
            if (w[0].0, w[0].1) == (w[1].0, w[1].1) {
                dups.push(w[1].2);
            }
        }
    }
    for f in dups {
        class[f as usize] = DUPLICATE;
    }
}

/// Connected pieces of a triangle list (triangles sharing a vertex), numbered in the order their
/// first triangle comes: each triangle's piece and each piece's area (summed in triangle order).
struct Pieces {
    tri_piece: Vec<usize>,
    area: Vec<f64>,
}

impl Pieces {
    /// Union-find over the `n` vertices of `tris`.
    fn of(n: usize, tris: &[[u32; 3]], positions: &[DVec3]) -> Pieces {
        let mut parent: Vec<u32> = (0..n as u32).collect();
        fn find(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                let g = parent[parent[x as usize] as usize];
                parent[x as usize] = g;
                x = g;
            }
            x
        }
        for t in tris {
            let a = find(&mut parent, t[0]);
            for &v in &t[1..] {
                let b = find(&mut parent, v);
                if a != b {
                    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                    parent[hi as usize] = lo;
                }
            }
        }
        let areas: Vec<f64> = tris
            .par_iter()
            .with_min_len(4096)
            .map(|t| {
                let [a, b, c] = t.map(|i| positions[i as usize]);
                0.5 * (b - a).cross(c - a).length()
            })
            .collect();
        let mut piece_of_root: Vec<u32> = vec![u32::MAX; n];
        let mut p = Pieces { tri_piece: Vec::with_capacity(tris.len()), area: Vec::new() };
        for (t, &area) in tris.iter().zip(&areas) {
            let root = find(&mut parent, t[0]) as usize;
            if piece_of_root[root] == u32::MAX {
                piece_of_root[root] = p.area.len() as u32;
                p.area.push(0.0);
            }
            let k = piece_of_root[root] as usize;
            p.area[k] += area;
            p.tri_piece.push(k);
        }
        p
    }

    /// The triangles of `kept` (those this was made of) whose piece has at least `fraction` of
    /// the largest piece's area, with their piece; the dropped counts go to `report`.
    fn keep_large(&self, kept: KeptTriangles, fraction: f64, report: &mut CleanReport) -> KeptTriangles {
        let largest = self.area.iter().cloned().fold(0.0, f64::max);
        let keep_piece: Vec<bool> = self.area.iter().map(|&a| a >= fraction * largest).collect();
        report.dropped_pieces = keep_piece.iter().filter(|&&k| !k).count();
        let cap = kept.tris.len();
        let mut out = KeptTriangles { faces: Vec::with_capacity(cap), tris: Vec::with_capacity(cap), piece: Vec::with_capacity(cap) };
        for ((&f, &t), &p) in kept.faces.iter().zip(&kept.tris).zip(&self.tri_piece) {
            if keep_piece[p] {
                out.faces.push(f);
                out.tris.push(t);
                out.piece.push(p);
            } else {
                report.dropped_piece_triangles += 1;
            }
        }
        out
    }
}

/// The kept triangles on the used representatives only, renumbered in input order.
struct Compacted {
    positions: Vec<DVec3>,
    triangles: Vec<[u32; 3]>,
    uv: Option<UvChannel>,
    /// Input vertex → output vertex.
    vertex_map: Vec<Option<u32>>,
    /// Representatives no kept triangle uses.
    unreferenced: usize,
}

impl Compacted {
    fn new(mesh: &Mesh, rep: &[u32], kept: &KeptTriangles) -> Compacted {
        let n = mesh.positions.len();
        let mut used = vec![false; n];
        for t in &kept.tris {
            for &v in t {
                used[v as usize] = true;
            }
        }
        let mut new_id: Vec<Option<u32>> = vec![None; n];
        let mut positions = Vec::new();
        for i in 0..n {
            if used[i] {
                new_id[i] = Some(positions.len() as u32);
                positions.push(mesh.positions[i]);
            }
        }
        Compacted {
            vertex_map: (0..n).map(|i| new_id[rep[i] as usize]).collect(),
            unreferenced: (0..n).filter(|&i| rep[i] == i as u32 && !used[i]).count(),
            triangles: kept.tris.iter().map(|t| t.map(|v| new_id[v as usize].unwrap_or(0))).collect(),
            uv: mesh.uv.as_ref().map(|uv| UvChannel { coords: uv.coords.clone(), triangles: kept.faces.iter().map(|&f| uv.triangles[f]).collect() }),
            positions,
        }
    }
}

/// Flips the triangles (and their UV triangles) that [`orientation_flips`] picks; returns how many.
fn orient(triangles: &mut [[u32; 3]], mut uv: Option<&mut UvChannel>, edges: &Edges, piece: &[usize], pieces: usize) -> usize {
    let flip = orientation_flips(triangles, edges, piece, pieces);
    let mut flipped = 0;
    for (f, &fl) in flip.iter().enumerate() {
        if fl {
            triangles[f].swap(1, 2);
            if let Some(uv) = uv.as_mut() {
                uv.triangles[f].swap(1, 2);
            }
            flipped += 1;
        }
    }
    flipped
}

/// Which triangles to flip so that neighbours across manifold edges wind consistently: breadth
/// first from the lowest triangle of each unvisited patch, then, per piece, the minority
/// orientation is the one flipped.
fn orientation_flips(triangles: &[[u32; 3]], edges: &Edges, piece: &[usize], pieces: usize) -> Vec<bool> {
    let nf = triangles.len();
    let mut flip = vec![false; nf];
    let mut visited = vec![false; nf];
    let mut patches: Vec<(usize, Vec<u32>)> = Vec::new();
    let mut queue = VecDeque::new();
    for seed in 0..nf {
        if visited[seed] {
            continue;
        }
        visited[seed] = true;
        let mut members = vec![seed as u32];
        queue.push_back(seed as u32);
        while let Some(f) = queue.pop_front() {
            let t = triangles[f as usize];
            // The sides in the current winding: as stored, or reversed (t0 → t2 → t1 runs the
            // stored sides 2, 1, 0 backwards).
            let sides = if flip[f as usize] { [2, 1, 0] } else { [0, 1, 2] };
            for k in sides {
                let (mut a, mut b) = (t[k], t[(k + 1) % 3]);
                if flip[f as usize] {
                    std::mem::swap(&mut a, &mut b);
                }
                let fs = edges.get(edges.side(f as usize, k)).faces;
                if fs.len() != 2 {
                    continue;
                }
                let g = if fs[0] == f { fs[1] } else { fs[0] };
                if visited[g as usize] {
                    continue;
                }
                visited[g as usize] = true;
                // Consistent neighbours run the shared edge the other way: b → a.
                flip[g as usize] = runs(&triangles[g as usize], a, b);
                members.push(g);
                queue.push_back(g);
            }
        }
        patches.push((piece[seed], members));
    }
    // Per piece: keep the orientation most triangles already have.
    let mut flipped_in_piece: Vec<(usize, usize)> = vec![(0, 0); pieces];
    for (p, members) in &patches {
        let e = &mut flipped_in_piece[*p];
        e.0 += members.iter().filter(|&&f| flip[f as usize]).count();
        e.1 += members.len();
    }
    for (p, members) in &patches {
        let (flipped, total) = flipped_in_piece[*p];
        if 2 * flipped > total {
            for &f in members {
                flip[f as usize] = !flip[f as usize];
            }
        }
    }
    flip
}

/// (border loops, holes). A loop is a connected set of border edges (edges of one triangle).
/// Each piece's longest loop is its outer edge when it is at least as long as the piece's
/// bounding-box diagonal (the rim of any open sheet is); every other loop is a hole. (A closed
/// scan with one hole has one short loop: a hole, not an edge.)
fn border_loops(positions: &[DVec3], triangles: &[[u32; 3]], edges: &Edges, piece: &[usize], pieces: usize) -> (usize, usize) {
    let n = positions.len();
    // Border edges in (lo, hi) order, with their piece.
    let border_edges: Vec<(u32, u32, usize)> = edges.iter().filter(|e| e.faces.len() == 1).map(|e| (e.lo, e.hi, piece[e.faces[0] as usize])).collect();
    if border_edges.is_empty() {
        return (0, 0);
    }
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); n];
    for &(a, b, _) in &border_edges {
        nbr[a as usize].push(b);
        nbr[b as usize].push(a);
    }
    // Components of the border graph, their lengths and pieces.
    let mut comp = vec![u32::MAX; n];
    let mut loops: Vec<(usize, f64)> = Vec::new(); // (piece, length)
    for &(a, _, p) in &border_edges {
        if comp[a as usize] != u32::MAX {
            continue;
        }
        let c = loops.len() as u32;
        let mut stack = vec![a];
        comp[a as usize] = c;
        while let Some(v) = stack.pop() {
            for &w in &nbr[v as usize] {
                if comp[w as usize] == u32::MAX {
                    comp[w as usize] = c;
                    stack.push(w);
                }
            }
        }
        loops.push((p, 0.0));
    }
    for &(a, b, _) in &border_edges {
        loops[comp[a as usize] as usize].1 += positions[a as usize].distance(positions[b as usize]);
    }
    // Piece bounding boxes (every vertex of a piece's triangles).
    let mut boxes: Vec<crate::Aabb> = vec![crate::Aabb::EMPTY; pieces];
    for (t, &p) in triangles.iter().zip(piece) {
        for &v in t {
            boxes[p] = boxes[p].grow(positions[v as usize]);
        }
    }
    // Each piece's longest loop (the first of equal lengths).
    let mut longest: Vec<Option<usize>> = vec![None; pieces];
    for (i, &(p, len)) in loops.iter().enumerate() {
        match longest[p] {
            Some(j) if len <= loops[j].1 => {}
            _ => longest[p] = Some(i),
        }
    }
    let outer = longest.iter().enumerate().filter(|&(p, i)| i.is_some_and(|i| loops[i].1 >= boxes[p].diagonal())).count();
    (loops.len(), loops.len() - outer)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A (k+1)×(k+1) vertex grid in the unit square, two triangles per cell, counter-clockwise.
    fn grid(k: usize) -> Mesh {
        let mut positions = Vec::new();
        for j in 0..=k {
            for i in 0..=k {
                positions.push(DVec3::new(i as f64 / k as f64, j as f64 / k as f64, 0.0));
            }
        }
        let w = (k + 1) as u32;
        let mut triangles = Vec::new();
        for j in 0..k as u32 {
            for i in 0..k as u32 {
                let a = j * w + i;
                triangles.push([a, a + 1, a + w + 1]);
                triangles.push([a, a + w + 1, a + w]);
            }
        }
        Mesh::new(positions, triangles)
    }

    #[test]
    fn clean_grid_is_unchanged() {
        let g = grid(4);
        let c = clean(&g, &CleanParams::default(), "grid").unwrap();
        assert!(!c.report.changed(), "{:?}", c.report);
        assert_eq!(c.mesh.positions, g.positions);
        assert_eq!(c.mesh.triangles, g.triangles);
        assert_eq!((c.report.border_loops, c.report.holes, c.report.pieces), (1, 0, 1));
    }

    #[test]
    fn repairs_duplicates_degenerates_noise_and_flips() {
        let mut g = grid(6);
        let n0 = g.positions.len() as u32;
        // A duplicate of vertex 8 used by one triangle: a crack the merge closes.
        g.positions.push(g.positions[8]);
        let t = g.triangles.iter().position(|t| t.contains(&8)).unwrap();
        for v in g.triangles[t].iter_mut() {
            if *v == 8 {
                *v = n0;
            }
        }
        // Degenerates: a repeated vertex, a collinear triple, a sliver, a duplicate triangle.
        g.positions.push(DVec3::new(0.5 / 6.0, 0.0, 0.0)); // on the edge 0–1
        g.positions.push(DVec3::new(0.5 / 6.0, 1e-6, 0.0)); // just off it
        g.triangles.push([3, 3, 4]);
        g.triangles.push([0, 1, n0 + 1]);
        g.triangles.push([0, 1, n0 + 2]);
        g.triangles.push(g.triangles[5]);
        // A flipped triangle.
        g.triangles[10].swap(1, 2);
        // A floating noise triangle far away, and a stray point.
        let m = g.positions.len() as u32;
        g.positions.extend([DVec3::new(3.0, 3.0, 0.0), DVec3::new(3.01, 3.0, 0.0), DVec3::new(3.0, 3.01, 0.0), DVec3::new(-2.0, 0.0, 0.0)]);
        g.triangles.push([m, m + 1, m + 2]);

        let c = clean(&g, &CleanParams::default(), "grid").unwrap();
        let r = &c.report;
        assert_eq!(r.merged_vertices, 1, "{r:?}");
        assert_eq!(r.repeated_vertex_triangles, 1, "{r:?}");
        assert_eq!(r.zero_area_triangles, 1, "{r:?}");
        assert_eq!(r.sliver_triangles, 1, "{r:?}");
        assert_eq!(r.duplicate_triangles, 1, "{r:?}");
        assert_eq!((r.pieces, r.dropped_pieces, r.dropped_piece_triangles), (2, 1, 1), "{r:?}");
        // The stray point, the two degenerate helpers, the noise triangle's three corners.
        assert_eq!(r.unreferenced_vertices, 6, "{r:?}");
        assert_eq!(r.flipped_triangles, 1, "{r:?}");
        assert_eq!((r.border_loops, r.holes, r.non_manifold_edges), (1, 0, 0), "{r:?}");
        assert_eq!(c.mesh.triangles.len(), grid(6).triangles.len());
        assert_eq!(c.mesh.positions.len(), grid(6).positions.len());
        let normals = c.mesh.face_normals();
        assert!(normals.iter().all(|n| n.z > 0.99), "orientation not consistent");
        assert_eq!(c.vertex_map[n0 as usize], c.vertex_map[8]);
        assert_eq!(c.vertex_map[(m + 3) as usize], None);
    }

    #[test]
    fn counts_holes_and_non_manifold_edges() {
        let mut g = grid(6);
        // Remove the two triangles of an interior cell: a hole.
        let a = 2 * 7 + 2;
        g.triangles.retain(|t| !(t[0] == a && (t[1] == a + 1 || t[1] == a + 8)));
        let c = clean(&g, &CleanParams::default(), "grid").unwrap();
        assert_eq!((c.report.border_loops, c.report.holes, c.report.non_manifold_edges), (2, 1, 0), "{:?}", c.report);
        // A fin on an interior edge: one non-manifold edge.
        let mut g = grid(6);
        g.positions.push(DVec3::new(0.75, 0.75, 0.3));
        let top = g.positions.len() as u32 - 1;
        g.triangles.push([5 * 7 + 5, 5 * 7 + 6, top]);
        let c = clean(&g, &CleanParams::default(), "grid").unwrap();
        assert_eq!(c.report.non_manifold_edges, 1, "{:?}", c.report);
    }

    #[test]
    fn all_degenerate_is_an_error() {
        let m = Mesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::new(2.0, 0.0, 0.0)], vec![[0, 1, 2], [0, 0, 1]]);
        let e = clean(&m, &CleanParams::default(), "flat.obj").unwrap_err();
        assert!(e.to_string().contains("flat.obj") && e.to_string().contains("degenerate"), "{e}");
    }

    #[test]
    fn disabled_is_identity() {
        let g = grid(3);
        let c = clean(&g, &CleanParams { enabled: false, ..Default::default() }, "g").unwrap();
        assert_eq!(c.mesh.triangles, g.triangles);
        assert!(!c.report.enabled);
    }
}
