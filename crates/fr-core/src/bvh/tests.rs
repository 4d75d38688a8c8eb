//! The BVH against hand-computed cases and brute force over random soups, near-degenerate
//! and far-from-origin inputs: results bit-identical, pruning conservative.

use super::build::{BNode, Prim, SAH_MAX_DEPTH, build_rec};
use super::layout::{Node, Packet, WIDTH, f32_down, f32_up};
use super::ray::RayPre;
use super::traverse::MAX_DEPTH;
use super::triangle::closest_on_segment;
use super::*;
use crate::batch::BATCH_SORT_MIN;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const A: DVec3 = DVec3::ZERO;
const B: DVec3 = DVec3::X;
const C: DVec3 = DVec3::Y;

fn one_triangle() -> Bvh {
    Bvh::new(&[A, B, C], &[[0, 1, 2]])
}

fn close(a: DVec3, b: DVec3) -> bool {
    (a - b).length() <= 1e-12 * (1.0 + a.length())
}

// ---- hand-computed cases -----------------------------------------------------------

#[test]
fn node_layout_is_compact() {
    assert_eq!(std::mem::size_of::<Node>(), 256);
    assert_eq!(std::mem::align_of::<Node>(), 64);
}

#[test]
fn closest_point_interior_edge_vertex() {
    let bvh = one_triangle();
    // Above the interior.
    let r = bvh.closest_point(DVec3::new(0.25, 0.25, 1.0), f64::INFINITY).unwrap();
    assert!(close(r.point, DVec3::new(0.25, 0.25, 0.0)), "{r:?}");
    assert!(close(r.barycentric, DVec3::new(0.5, 0.25, 0.25)), "{r:?}");
    assert!((r.distance - 1.0).abs() < 1e-15 && r.triangle == 0);
    // Near edge ab (y < 0).
    let r = bvh.closest_point(DVec3::new(0.5, -1.0, 0.5), f64::INFINITY).unwrap();
    assert!(close(r.point, DVec3::new(0.5, 0.0, 0.0)) && close(r.barycentric, DVec3::new(0.5, 0.5, 0.0)), "{r:?}");
    assert!((r.distance - 1.25f64.sqrt()).abs() < 1e-15);
    // Near the hypotenuse bc.
    let r = bvh.closest_point(DVec3::new(1.0, 1.0, 0.0), f64::INFINITY).unwrap();
    assert!(close(r.point, DVec3::new(0.5, 0.5, 0.0)) && close(r.barycentric, DVec3::new(0.0, 0.5, 0.5)), "{r:?}");
    assert!((r.distance - 0.5f64.sqrt()).abs() < 1e-15);
    // Near edge ca (x < 0).
    let r = bvh.closest_point(DVec3::new(-2.0, 0.75, -1.0), f64::INFINITY).unwrap();
    assert!(close(r.point, DVec3::new(0.0, 0.75, 0.0)) && close(r.barycentric, DVec3::new(0.25, 0.0, 0.75)), "{r:?}");
    // Near the vertices.
    let r = bvh.closest_point(DVec3::new(-1.0, -1.0, 0.0), f64::INFINITY).unwrap();
    assert_eq!((r.point, r.barycentric), (A, DVec3::X));
    assert!((r.distance - 2f64.sqrt()).abs() < 1e-15);
    let r = bvh.closest_point(DVec3::new(2.0, -1.0, 0.3), f64::INFINITY).unwrap();
    assert_eq!((r.point, r.barycentric), (B, DVec3::Y));
    let r = bvh.closest_point(DVec3::new(-0.1, 3.0, 0.0), f64::INFINITY).unwrap();
    assert_eq!((r.point, r.barycentric), (C, DVec3::Z));
    // On the triangle itself.
    let r = bvh.closest_point(DVec3::new(0.1, 0.2, 0.0), f64::INFINITY).unwrap();
    assert!(r.distance < 1e-15, "{r:?}");
}

#[test]
fn closest_point_on_degenerate_triangles() {
    // Collinear corners: the closest point on the segments.
    let p = [DVec3::ZERO, DVec3::X, 2.0 * DVec3::X, DVec3::new(5.0, 5.0, 5.0)];
    let bvh = Bvh::new(&p, &[[0, 1, 2]]);
    let r = bvh.closest_point(DVec3::new(1.5, 1.0, 0.0), f64::INFINITY).unwrap();
    assert!(close(r.point, DVec3::new(1.5, 0.0, 0.0)) && (r.distance - 1.0).abs() < 1e-15, "{r:?}");
    let w = r.barycentric;
    assert!(close(w.x * p[0] + w.y * p[1] + w.z * p[2], r.point) && (w.element_sum() - 1.0).abs() < 1e-15);
    // All corners coincide.
    let bvh = Bvh::new(&p, &[[3, 3, 3]]);
    let r = bvh.closest_point(DVec3::new(5.0, 5.0, 6.0), f64::INFINITY).unwrap();
    assert_eq!(r.point, p[3]);
    assert_eq!(r.distance, 1.0);
    assert!((r.barycentric.element_sum() - 1.0).abs() < 1e-15);
    // Rays never hit a zero-area triangle.
    assert!(bvh.line_hit(DVec3::new(5.0, 5.0, 6.0), -DVec3::Z, 10.0).is_none());
}

#[test]
fn max_distance_is_respected_and_inclusive() {
    let bvh = one_triangle();
    let p = DVec3::new(0.25, 0.25, 1.0);
    assert!(bvh.closest_point(p, 0.99).is_none());
    assert_eq!(bvh.closest_point(p, 1.0).unwrap().distance, 1.0);
    assert!(bvh.closest_point(p, -1.0).is_none());
    assert!(bvh.closest_point(p, f64::NAN).is_none());
    assert!(bvh.closest_point(DVec3::splat(f64::NAN), 1.0).is_none());
}

#[test]
fn empty_bvh_answers_none() {
    for bvh in [Bvh::new(&[], &[]), Bvh::new(&[DVec3::splat(f64::NAN), B, C], &[[0, 1, 2]])] {
        assert!(bvh.is_empty());
        assert_eq!(bvh.len(), 0);
        assert_eq!(bvh.bounds(), Aabb::EMPTY);
        assert!(bvh.closest_point(DVec3::ZERO, f64::INFINITY).is_none());
        assert!(bvh.ray_hit(DVec3::ZERO, DVec3::Z, 0.0, f64::INFINITY).is_none());
        assert!(bvh.line_hit(DVec3::ZERO, DVec3::Z, f64::INFINITY).is_none());
        assert_eq!(bvh.closest_points(&[DVec3::ZERO; 3], 1.0), vec![None; 3]);
        assert_eq!(bvh.line_hits(&[DVec3::ZERO; 2], &[DVec3::Z; 2], 1.0), vec![None; 2]);
    }
    let bvh = Bvh::from_mesh(&Mesh::default());
    assert!(bvh.is_empty());
}

#[test]
fn ray_hits_at_known_t() {
    let bvh = one_triangle();
    let o = DVec3::new(0.25, 0.25, 2.0);
    let d = DVec3::new(0.0, 0.0, -2.0); // not unit: t in units of dir
    let h = bvh.ray_hit(o, d, 0.0, f64::INFINITY).unwrap();
    assert_eq!(h.t, 1.0);
    assert!(close(h.point, DVec3::new(0.25, 0.25, 0.0)) && close(h.barycentric, DVec3::new(0.5, 0.25, 0.25)), "{h:?}");
    assert_eq!(h.triangle, 0);
    // Interval bounds are inclusive and respected.
    assert!(bvh.ray_hit(o, d, 0.0, 0.99).is_none());
    assert!(bvh.ray_hit(o, d, 1.01, 5.0).is_none());
    assert_eq!(bvh.ray_hit(o, d, 1.0, 1.0).unwrap().t, 1.0);
    // Behind the origin: no ray hit, but a line hit at negative t.
    assert!(bvh.ray_hit(o, -d, 0.0, f64::INFINITY).is_none());
    assert_eq!(bvh.line_hit(o, -d, 10.0).unwrap().t, -1.0);
    // Oblique ray, both windings.
    let h = bvh.ray_hit(DVec3::new(0.0, 0.0, -1.0), DVec3::new(0.2, 0.3, 1.0), 0.0, 2.0).unwrap();
    assert!((h.t - 1.0).abs() < 1e-15 && close(h.point, DVec3::new(0.2, 0.3, 0.0)), "{h:?}");
    // Misses outside the triangle.
    assert!(bvh.ray_hit(DVec3::new(0.6, 0.6, 1.0), -DVec3::Z, 0.0, 10.0).is_none());
    // Degenerate arguments.
    assert!(bvh.ray_hit(o, DVec3::ZERO, 0.0, 10.0).is_none());
    assert!(bvh.ray_hit(o, d, 2.0, 1.0).is_none());
    assert!(bvh.ray_hit(o, d, f64::NAN, 1.0).is_none());
}

#[test]
fn ray_parallel_to_triangle_misses() {
    let bvh = one_triangle();
    assert!(bvh.ray_hit(DVec3::new(-1.0, 0.2, 0.5), DVec3::X, f64::NEG_INFINITY, f64::INFINITY).is_none());
    assert!(bvh.line_hit(DVec3::new(-1.0, 0.2, -0.5), DVec3::new(1.0, 0.3, 0.0), f64::INFINITY).is_none());
}

#[test]
fn line_hit_picks_nearer_side_and_filter_skips() {
    // Triangle 0 at z = +1, triangle 1 at z = −0.5 (same footprint).
    let p = [
        DVec3::new(0.0, 0.0, 1.0),
        DVec3::new(1.0, 0.0, 1.0),
        DVec3::new(0.0, 1.0, 1.0),
        DVec3::new(0.0, 0.0, -0.5),
        DVec3::new(1.0, 0.0, -0.5),
        DVec3::new(0.0, 1.0, -0.5),
    ];
    let bvh = Bvh::new(&p, &[[0, 1, 2], [3, 5, 4]]);
    let o = DVec3::new(0.25, 0.25, 0.0);
    let h = bvh.line_hit(o, DVec3::Z, 10.0).unwrap();
    assert_eq!((h.triangle, h.t), (1, -0.5));
    assert!(close(h.point, DVec3::new(0.25, 0.25, -0.5)));
    let h = bvh.line_hit(o, -2.0 * DVec3::Z, 10.0).unwrap();
    assert_eq!((h.triangle, h.t), (1, 0.25));
    assert!(bvh.line_hit(o, DVec3::Z, 0.4).is_none());
    assert_eq!(bvh.line_hit(o, DVec3::Z, 0.5).unwrap().triangle, 1);
    // The ray only looks forward.
    assert_eq!(bvh.ray_hit(o, DVec3::Z, 0.0, 10.0).unwrap().triangle, 0);
    // The filter rejects triangle 1: the far side's hit is returned.
    let h = bvh.line_hit_filtered(o, DVec3::Z, 10.0, |f, _| f != 1).unwrap();
    assert_eq!((h.triangle, h.t), (0, 1.0));
    assert!(bvh.line_hit_filtered(o, DVec3::Z, 10.0, |_, t| t < -1.0).is_none());
    let hs = bvh.line_hits_filtered(&[o, o], &[DVec3::Z, DVec3::Z], 10.0, |q, f, _| q == 0 || f == 0);
    assert_eq!((hs[0].unwrap().triangle, hs[1].unwrap().triangle), (1, 0));
}

#[test]
fn shared_edges_and_vertices_never_leak() {
    // A 4×4 grid of unit squares, two triangles each; rays through edges and vertices.
    let n = 4;
    let mut pos = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            pos.push(DVec3::new(i as f64, j as f64, 0.0));
        }
    }
    let mut tri = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let v = (j * (n + 1) + i) as u32;
            let w = n as u32 + 1;
            tri.push([v, v + 1, v + w + 1]);
            tri.push([v, v + w + 1, v + w]);
        }
    }
    let bvh = Bvh::new(&pos, &tri);
    for k in 0..=4 * n {
        for l in 0..=4 * n {
            let (x, y) = (k as f64 * 0.25, l as f64 * 0.25);
            let o = DVec3::new(x, y, 3.0);
            for d in [DVec3::new(0.0, 0.0, -1.0), DVec3::new(0.0, 0.0, -7.0)] {
                let h = bvh.ray_hit(o, d, 0.0, f64::INFINITY).unwrap_or_else(|| panic!("leak at ({x}, {y})"));
                assert!((h.t * d.length() - 3.0).abs() < 1e-12);
            }
            // Oblique rays aimed exactly at interior grid vertices and edge points (the
            // rounded direction may pass just outside a *border* edge, legitimately).
            if k == 0 || l == 0 || k == 4 * n || l == 4 * n {
                continue;
            }
            let target = DVec3::new(x, y, 0.0);
            for o2 in [DVec3::new(0.37, 1.91, 2.3), DVec3::new(3.3, -0.7, -1.1)] {
                assert!(bvh.ray_hit(o2, target - o2, 0.0, 2.0).is_some(), "leak at ({x}, {y}) from {o2}");
                assert!(bvh.line_hit(o2, o2 - target, 2.0).is_some(), "leak at ({x}, {y}) from {o2}");
            }
        }
    }
}

#[test]
fn lines_from_inside_a_closed_mesh_always_hit() {
    let (pos, tri) = crate::testing::icosphere(3);
    let bvh = Bvh::new(&pos, &tri);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..3000 {
        let o = DVec3::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
        // Aim at vertices (hits exactly on shared vertices) and at random directions.
        let d = if rng.random_bool(0.5) { pos[rng.random_range(0..pos.len())] - o } else { random_dir(&mut rng) };
        let h = bvh.line_hit(o, d, f64::INFINITY).expect("line leaked out of a closed mesh");
        let r = bvh.ray_hit(o, d, 0.0, f64::INFINITY).expect("ray leaked out of a closed mesh");
        assert!(h.t.abs() <= r.t);
    }
}

// ---- brute force agreement -------------------------------------------------------------

fn random_dir(rng: &mut ChaCha8Rng) -> DVec3 {
    loop {
        let d = DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        if d.length_squared() > 1e-3 && d.length_squared() <= 1.0 {
            return d;
        }
    }
}

/// A random soup: mostly small triangles in the unit cube, some large, some degenerate.
fn soup(rng: &mut ChaCha8Rng, n: usize) -> (Vec<DVec3>, Vec<[u32; 3]>) {
    let mut pos = Vec::new();
    let mut tri = Vec::new();
    for _ in 0..n {
        let c = DVec3::new(rng.random(), rng.random(), rng.random());
        let s = if rng.random_bool(0.05) { 0.8 } else { rng.random_range(0.01..0.15) };
        let a = c + s * random_dir(rng);
        let b = c + s * random_dir(rng);
        let d = match rng.random_range(0..20) {
            0 => a,                  // repeated corner
            1 => a + 0.37 * (b - a), // collinear
            _ => c + s * random_dir(rng),
        };
        let k = pos.len() as u32;
        pos.extend([a, b, d]);
        tri.push([k, k + 1, k + 2]);
    }
    // A few triangles sharing vertices (fans), for exact ties.
    let k = pos.len() as u32;
    pos.extend([DVec3::splat(0.5), DVec3::new(0.9, 0.5, 0.5), DVec3::new(0.5, 0.9, 0.5), DVec3::new(0.5, 0.5, 0.9)]);
    tri.extend([[k, k + 1, k + 2], [k, k + 2, k + 3], [k, k + 3, k + 1]]);
    (pos, tri)
}

fn brute_closest(pos: &[DVec3], tri: &[[u32; 3]], p: DVec3, max_d: f64) -> Option<ClosestPoint> {
    let mut best: Option<(f64, u32, DVec3, DVec3)> = None;
    for (f, t) in tri.iter().enumerate() {
        let (q, w) = closest_point_on_triangle(p, pos[t[0] as usize], pos[t[1] as usize], pos[t[2] as usize]);
        let d2 = (p - q).length_squared();
        if d2 <= max_d * max_d && best.is_none_or(|b| d2 < b.0) {
            best = Some((d2, f as u32, q, w));
        }
    }
    best.map(|(d2, f, q, w)| ClosestPoint { point: q, triangle: f, barycentric: w, distance: d2.sqrt() })
}

fn brute_cast(pos: &[DVec3], tri: &[[u32; 3]], o: DVec3, d: DVec3, lo: f64, hi: f64, line: bool) -> Option<RayHit> {
    let pre = RayPre::new(Ray::new(o, d), [0.0; 3]);
    let mut best: Option<(f64, RayHit)> = None;
    for (f, t) in tri.iter().enumerate() {
        let c = [pos[t[0] as usize], pos[t[1] as usize], pos[t[2] as usize]];
        if let Some((t, u, v, w, inv)) = pre.triangle(&c) {
            let key = if line { t.abs() } else { t };
            if t >= lo && t <= hi && best.is_none_or(|b| key < b.0) {
                let bary = DVec3::new(u * inv, v * inv, w * inv);
                let point = c[0] * bary.x + c[1] * bary.y + c[2] * bary.z;
                best = Some((key, RayHit { t, point, triangle: f as u32, barycentric: bary }));
            }
        }
    }
    best.map(|b| b.1)
}

/// Möller–Trumbore, as an independent reference for the watertight test.
fn moller_trumbore(o: DVec3, d: DVec3, [a, b, c]: [DVec3; 3]) -> Option<f64> {
    let e1 = b - a;
    let e2 = c - a;
    let pv = d.cross(e2);
    let det = e1.dot(pv);
    if det.abs() < 1e-300 {
        return None;
    }
    let tv = o - a;
    let u = tv.dot(pv) / det;
    let qv = tv.cross(e1);
    let v = d.dot(qv) / det;
    (u >= 0.0 && v >= 0.0 && u + v <= 1.0).then(|| e2.dot(qv) / det)
}

#[test]
fn triangle_primitives_match_independent_references() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..20000 {
        let [a, b, c] = [random_dir(&mut rng), random_dir(&mut rng), random_dir(&mut rng)];
        let p = 2.0 * random_dir(&mut rng);
        // Closest point: projection if inside, else the nearest edge point.
        let (q, w) = closest_point_on_triangle(p, a, b, c);
        let n = (b - a).cross(c - a);
        let proj = p - n * ((p - a).dot(n) / n.length_squared());
        let area = |x: DVec3, y: DVec3, z: DVec3| (y - x).cross(z - x).dot(n);
        let bw = DVec3::new(area(proj, b, c), area(a, proj, c), area(a, b, proj)) / n.length_squared();
        let reference = if bw.min_element() >= 0.0 {
            proj
        } else {
            [closest_on_segment(p, a, b).0, closest_on_segment(p, b, c).0, closest_on_segment(p, c, a).0]
                .into_iter()
                .min_by(|x, y| (p - *x).length_squared().total_cmp(&(p - *y).length_squared()))
                .unwrap()
        };
        assert!(((p - q).length() - (p - reference).length()).abs() < 1e-9, "{p} {a} {b} {c}");
        assert!(close(w.x * a + w.y * b + w.z * c, q) && w.min_element() >= 0.0 && (w.element_sum() - 1.0).abs() < 1e-12);
        // Ray test against Möller–Trumbore (random rays essentially never graze an edge).
        let o = 2.0 * random_dir(&mut rng);
        let d = random_dir(&mut rng) * rng.random_range(0.1..10.0);
        let ours = RayPre::new(Ray::new(o, d), [0.0; 3]).triangle(&[a, b, c]).map(|h| h.0);
        let mt = moller_trumbore(o, d, [a, b, c]);
        assert_eq!(ours.is_some(), mt.is_some(), "{o} {d}");
        if let (Some(x), Some(y)) = (ours, mt) {
            assert!((x - y).abs() <= 1e-9 * (1.0 + y.abs()), "{x} {y}");
        }
    }
}

#[test]
fn closest_point_agrees_with_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    for case in 0..8 {
        let n = [200, 2000, 700, 1500, 300, 1000, 250, 1800][case];
        let (pos, tri) = soup(&mut rng, n);
        let bvh = Bvh::new(&pos, &tri);
        assert_eq!(bvh.len(), tri.len());
        let mut queries = Vec::new();
        for _ in 0..400 {
            let p = if rng.random_bool(0.2) {
                pos[rng.random_range(0..pos.len())] // exactly on a vertex: ties
            } else {
                DVec3::new(rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5))
            };
            let max_d = if rng.random_bool(0.5) { f64::INFINITY } else { rng.random_range(0.0..0.2) };
            let got = bvh.closest_point(p, max_d);
            let want = brute_closest(&pos, &tri, p, max_d);
            assert_eq!(got.is_some(), want.is_some(), "case {case}: {p} {max_d}");
            if let (Some(g), Some(w)) = (got, want) {
                assert!((g.distance - w.distance).abs() <= 1e-9 * w.distance.max(1e-300), "{g:?} {w:?}");
                assert_eq!(g, w, "not bit-identical to brute force");
                let t = tri[g.triangle as usize];
                let on = g.barycentric.x * pos[t[0] as usize] + g.barycentric.y * pos[t[1] as usize] + g.barycentric.z * pos[t[2] as usize];
                assert!(close(on, g.point) && g.barycentric.min_element() >= 0.0, "{g:?}");
                assert!((g.barycentric.element_sum() - 1.0).abs() < 1e-12);
                assert!(((g.point - p).length() - g.distance).abs() <= 1e-12);
            }
            queries.push((p, max_d));
        }
        // Batch equals single queries.
        let ps: Vec<DVec3> = queries.iter().map(|q| q.0).collect();
        let batch = bvh.closest_points(&ps, 0.1);
        for (p, b) in ps.iter().zip(&batch) {
            assert_eq!(*b, bvh.closest_point(*p, 0.1));
        }
    }
}

fn random_ray(rng: &mut ChaCha8Rng) -> (DVec3, DVec3) {
    let o = DVec3::new(rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5));
    let mut d = random_dir(rng) * rng.random_range(0.05..20.0);
    match rng.random_range(0..10) {
        0 => d.x = 0.0, // axis-parallel components: infinite inverse
        1 => {
            d.y = 0.0;
            d.z = 0.0;
        }
        _ => {}
    }
    if d == DVec3::ZERO {
        d = DVec3::Z;
    }
    (o, d)
}

#[test]
fn ray_and_line_hits_agree_with_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for case in 0..8 {
        let n = [2000, 200, 1200, 500, 1600, 900, 350, 1100][case];
        let (pos, tri) = soup(&mut rng, n);
        let bvh = Bvh::new(&pos, &tri);
        let mut os = Vec::new();
        let mut ds = Vec::new();
        let mut hits = 0;
        for _ in 0..500 {
            let (o, d) = random_ray(&mut rng);
            let (lo, hi) = match rng.random_range(0..3) {
                0 => (0.0, f64::INFINITY),
                1 => (rng.random_range(-0.1..0.1), rng.random_range(0.0..1.0) / d.length()),
                _ => (f64::NEG_INFINITY, f64::INFINITY),
            };
            let got = bvh.ray_hit(o, d, lo, hi);
            let want = brute_cast(&pos, &tri, o, d, lo, hi, false);
            assert_eq!(got.is_some(), want.is_some(), "ray case {case}: {o} {d} [{lo}, {hi}]");
            if let (Some(g), Some(w)) = (got, want) {
                assert!((g.t - w.t).abs() <= 1e-9 * (1.0 + w.t.abs()));
                assert_eq!(g, w);
                hits += 1;
            }
            let max_t = if rng.random_bool(0.5) { f64::INFINITY } else { rng.random_range(0.0..0.5) / d.length() };
            // Both ways in one traversal: bit-identical to the two rays.
            let (fw, bw) = bvh.ray_hit_both_ways(o, d, max_t);
            assert_eq!(fw, bvh.ray_hit(o, d, 0.0, max_t), "forward, case {case}: {o} {d} {max_t}");
            assert_eq!(bw, bvh.ray_hit(o, -d, 0.0, max_t), "backward, case {case}: {o} {d} {max_t}");
            assert_eq!(bw, brute_cast(&pos, &tri, o, -d, 0.0, max_t, false));
            let got = bvh.line_hit(o, d, max_t);
            let want = brute_cast(&pos, &tri, o, d, -max_t, max_t, true);
            assert_eq!(got.is_some(), want.is_some(), "line case {case}: {o} {d} {max_t}");
            if let (Some(g), Some(w)) = (got, want) {
                assert!((g.t - w.t).abs() <= 1e-9 * (1.0 + w.t.abs()));
                assert_eq!(g, w);
                let t = tri[g.triangle as usize];
                let on = g.barycentric.x * pos[t[0] as usize] + g.barycentric.y * pos[t[1] as usize] + g.barycentric.z * pos[t[2] as usize];
                assert!(close(on, g.point) && (g.point - (o + g.t * d)).length() < 1e-9);
            }
            os.push(o);
            ds.push(d);
        }
        assert!(hits > 50, "too few hits to be a test: {hits}");
        let batch = bvh.line_hits(&os, &ds, 0.3);
        for i in 0..os.len() {
            assert_eq!(batch[i], bvh.line_hit(os[i], ds[i], 0.3));
        }
    }
}

#[test]
fn results_identical_on_one_and_two_threads() {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    // Large enough for the parallel build to kick in.
    let (pos, tri) = soup(&mut rng, 20000);
    let ps: Vec<DVec3> = (0..5000).map(|_| DVec3::new(rng.random(), rng.random(), rng.random())).collect();
    let ds: Vec<DVec3> = (0..5000).map(|_| random_dir(&mut rng)).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let bvh = Bvh::new(&pos, &tri);
            let cp = bvh.closest_points(&ps, f64::INFINITY);
            let lh = bvh.line_hits(&ps, &ds, f64::INFINITY);
            ((bvh.nodes, bvh.packets, bvh.ids), cp, lh)
        })
    };
    let one = run(1);
    let two = run(2);
    assert!(one == two, "results depend on the thread count");
    // Large batches run in Morton order internally: still the single-query answers, in order.
    assert!(ps.len() >= BATCH_SORT_MIN);
    let bvh = Bvh::new(&pos, &tri);
    for i in 0..ps.len() {
        assert_eq!(one.1[i], bvh.closest_point(ps[i], f64::INFINITY));
        assert_eq!(one.2[i], bvh.line_hit(ps[i], ds[i], f64::INFINITY));
    }
    let rays = bvh.ray_hits(&ps, &ds, 0.0, f64::INFINITY);
    let both = bvh.ray_hits_both_ways(&ps, &ds, f64::INFINITY);
    for i in 0..ps.len() {
        assert_eq!(rays[i], bvh.ray_hit(ps[i], ds[i], 0.0, f64::INFINITY));
        assert_eq!(both[i], (rays[i], bvh.ray_hit(ps[i], -ds[i], 0.0, f64::INFINITY)));
    }
    let filt = bvh.line_hits_filtered(&ps, &ds, f64::INFINITY, |q, f, _| (q as u32 ^ f) & 1 == 0);
    for i in 0..ps.len() {
        assert_eq!(filt[i], bvh.line_hit_filtered(ps[i], ds[i], f64::INFINITY, |f, _| (i as u32 ^ f) & 1 == 0));
    }
}

#[test]
fn pathological_inputs_build_shallow_trees() {
    // Many triangles with the same centroid, and a long thin strip.
    let mut pos = Vec::new();
    let mut tri = Vec::new();
    for i in 0..3000u32 {
        let s = 1.0 + i as f64 * 1e-3;
        pos.extend([DVec3::new(-s, 0.0, 0.0), DVec3::new(s, 0.0, s * 0.1), DVec3::new(0.0, 0.0, -s * 0.1)]);
        tri.push([3 * i, 3 * i + 1, 3 * i + 2]);
    }
    for i in 0..45u32 {
        let x = 1000f64.powi(i as i32); // exponentially spread: SAH peels one at a time
        let k = pos.len() as u32;
        pos.extend([DVec3::new(x, 1.0, 0.0), DVec3::new(x + 1.0, 1.0, 0.0), DVec3::new(x, 2.0, 0.0)]);
        tri.push([k, k + 1, k + 2]);
    }
    let bvh = Bvh::new(&pos, &tri);
    // Depth of the binary build tree (the median fallback starts at SAH_MAX_DEPTH) and of
    // the 8-wide tree made from it.
    fn build_depth(b: &BNode) -> usize {
        match b {
            BNode::Leaf { .. } => 0,
            BNode::Inner { kids, .. } => 1 + build_depth(&kids[0]).max(build_depth(&kids[1])),
        }
    }
    fn depth(bvh: &Bvh, i: u32) -> usize {
        let n = &bvh.nodes[i as usize];
        (0..WIDTH).filter(|&k| n.count[k] == 0).map(|k| 1 + depth(bvh, n.index[k])).max().unwrap_or(0)
    }
    let prims: Vec<Prim> = tri
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| pos[i as usize]);
            Prim { lo: a.min(b).min(c), hi: a.max(b).max(c), c: (a + b + c) / 3.0 }
        })
        .collect();
    let bd = build_depth(&build_rec(&prims, &mut (0..prims.len() as u32).collect::<Vec<_>>(), 0, 0));
    assert!(bd > SAH_MAX_DEPTH && bd <= 62, "build depth {bd}: the median fallback is not exercised");
    let d = depth(&bvh, 0);
    assert!(d <= bd && d < MAX_DEPTH, "depth {d} of the 8-wide tree");
    let p = DVec3::new(0.5, 0.3, 0.0);
    assert_eq!(bvh.closest_point(p, f64::INFINITY), brute_closest(&pos, &tri, p, f64::INFINITY));
    for x in [1000f64.powi(2) + 0.2, 1000f64.powi(4) + 0.2] {
        let o = DVec3::new(x, 1.1, 1.0);
        let h = bvh.ray_hit(o, -DVec3::Z, 0.0, 5.0);
        assert_eq!(h, brute_cast(&pos, &tri, o, -DVec3::Z, 0.0, 5.0, false));
        assert!(h.is_some());
    }
}

// ---- the f32 fast paths are conservative ----------------------------------------------

/// A random ray of every kind the casts meet: unit and badly scaled directions, origins near
/// and far (up to 10⁶ scene sizes), in a scene offset from the coordinate origin.
fn wild_ray(rng: &mut ChaCha8Rng, offset: DVec3) -> (DVec3, DVec3) {
    let far = 10f64.powf(rng.random_range(-1.0..6.0));
    let o = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * far;
    let mut d = random_dir(rng) * 10f64.powf(rng.random_range(-3.0..3.0));
    if rng.random_bool(0.2) {
        d[rng.random_range(0..3)] *= 1e-7; // nearly parallel to a slab
    }
    (o, d)
}

#[test]
fn f32_slab_test_contains_the_exact_interval() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut checked = 0;
    for case in 0..4000 {
        let offset = if case % 2 == 0 { DVec3::ZERO } else { DVec3::new(1e4, -3e3, 2e4) };
        // Eight random child boxes, sizes from 1e-4 to 1 around the offset.
        let mut n = Node::UNUSED;
        let mut boxes = Vec::new();
        for k in 0..WIDTH {
            let c = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let h = DVec3::new(rng.random(), rng.random(), rng.random()) * 10f64.powf(rng.random_range(-4.0..0.0));
            let (lo, hi) = (c - h, c + h);
            for a in 0..3 {
                n.lo[a][k] = f32_down(lo[a]);
                n.hi[a][k] = f32_up(hi[a]);
            }
            n.count[k] = 0;
            boxes.push([0, 1, 2].map(|a| (n.lo[a][k] as f64, n.hi[a][k] as f64)));
        }
        let coord_max = [0, 1, 2].map(|a| (offset[a].abs() + 2.0) * (1.0 + 1e-6));
        let (o, mut d) = wild_ray(&mut rng, offset);
        if rng.random_bool(0.7) {
            // Aim at a point of one of the boxes.
            let bx = boxes[rng.random_range(0..WIDTH)];
            let q = DVec3::new(rng.random_range(bx[0].0..bx[0].1), rng.random_range(bx[1].0..bx[1].1), rng.random_range(bx[2].0..bx[2].1));
            d = (q - o) * 10f64.powf(rng.random_range(-3.0..3.0));
        }
        let pre = RayPre::new(Ray::new(o, d), coord_max);
        if !pre.fast {
            continue;
        }
        let (lo, hi) = (-rng.random_range(0.0..1e3), rng.random_range(0.0..1e3));
        let (a, b) = pre.slabs(&n, f32_down(lo), f32_up(hi));
        for (k, bx) in boxes.iter().enumerate() {
            // The interval in f64 (its rounding is ~1e-16 relative, far below f32's).
            let (mut ea, mut eb) = (lo, hi);
            for ax in 0..3 {
                let (p0, p1) = ((bx[ax].0 - o[ax]) / d[ax], (bx[ax].1 - o[ax]) / d[ax]);
                ea = ea.max(p0.min(p1));
                eb = eb.min(p0.max(p1));
            }
            if ea <= eb {
                let slack = 1e-12 * (ea.abs() + eb.abs());
                assert!(a[k] as f64 <= ea + slack && b[k] as f64 >= eb - slack, "case {case} lane {k}: f32 [{}, {}] misses f64 [{ea}, {eb}]", a[k], b[k]);
                checked += 1;
            }
        }
        for k in 0..WIDTH {
            // Unused slots never hit.
            let mut u = n;
            u.lo[0][k] = f32::INFINITY;
            u.hi[0][k] = f32::NEG_INFINITY;
            let (ua, ub) = pre.slabs(&u, f32_down(lo), f32_up(hi));
            assert!(!(ua[k] <= ub[k]));
        }
    }
    assert!(checked > 2000, "only {checked} intersecting boxes checked");
}

#[test]
fn triangle_prefilter_keeps_every_exact_hit() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut hits = 0;
    for case in 0..20000 {
        let offset = if case % 2 == 0 { DVec3::ZERO } else { DVec3::new(-2e3, 5e2, 1e4) };
        let scale = 10f64.powf(rng.random_range(-4.0..0.0));
        let tris: Vec<[DVec3; 3]> = (0..WIDTH)
            .map(|_| {
                let c = offset + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                [0; 3].map(|_| c + DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * scale)
            })
            .collect();
        let count = rng.random_range(1..=WIDTH);
        let p = Packet::new(&tris[..count]);
        // Aim at a corner, an edge point or an interior point of one triangle (the hard
        // cases: the exact test counts edges and corners as inside), from near or far.
        let t = tris[rng.random_range(0..count)];
        let (w1, w2) = match rng.random_range(0..3) {
            0 => (0.0, 0.0),
            1 => (rng.random::<f64>(), 0.0),
            _ => (rng.random::<f64>() * 0.5, rng.random::<f64>() * 0.5),
        };
        let target = t[0] + (t[1] - t[0]) * w1 + (t[2] - t[0]) * w2;
        let (o, mut d) = wild_ray(&mut rng, offset);
        if rng.random_bool(0.7) {
            d = target - o;
        }
        let coord_max = [0, 1, 2].map(|a| (offset[a].abs() + 1.0 + scale) * (1.0 + 1e-6));
        let pre = RayPre::new(Ray::new(o, d), coord_max);
        let cand = pre.candidates(&p, count);
        assert_eq!(cand & !((1u32 << count) - 1), 0, "lanes past the count");
        for (l, t) in tris[..count].iter().enumerate() {
            if pre.triangle(t).is_some() {
                hits += 1;
                assert!(cand & (1 << l) != 0, "case {case}: exact hit on lane {l} filtered out");
            }
        }
    }
    assert!(hits > 10000, "only {hits} exact hits checked");
}

#[test]
fn casts_agree_with_brute_force_far_from_the_origin_and_along_axes() {
    // A soup offset by 10⁴ (f32 keeps ~1e-3 there), rays along the axes (the f64 slab path)
    // and from far away (a wide f32 margin): still the brute-force answers.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (pos, tri) = soup(&mut rng, 3000);
    let off = DVec3::new(1e4, -2e4, 5e3);
    let pos: Vec<DVec3> = pos.iter().map(|&p| p + off).collect();
    let bvh = Bvh::new(&pos, &tri);
    for i in 0..3000 {
        let (o, d) = if i % 3 == 0 {
            let mut d = DVec3::ZERO;
            d[i % 2 * 2] = if i % 4 < 2 { 1.0 } else { -1.0 };
            (off + DVec3::new(rng.random(), rng.random(), rng.random()), d)
        } else {
            wild_ray(&mut rng, off + DVec3::splat(0.5))
        };
        assert_eq!(bvh.ray_hit(o, d, 0.0, f64::INFINITY), brute_cast(&pos, &tri, o, d, 0.0, f64::INFINITY, false), "ray {i}");
        assert_eq!(bvh.line_hit(o, d, f64::INFINITY), brute_cast(&pos, &tri, o, d, f64::NEG_INFINITY, f64::INFINITY, true), "line {i}");
    }
}
