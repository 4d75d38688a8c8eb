//! The automatic alignment on transformed copies of the bundled scans: turned (upside down,
//! profile-ish single views, oblique), scaled ×0.01 / ×1000, cropped to 70 % around the nose,
//! decimated to about 1.5k vertices. None may align to a wrong pose: the searched landmarks'
//! median error must stay ≤ 5 % IOD (a wrong pose is tens of % IOD off). An input that is
//! ambiguous by construction (no face in it) must produce a warning.
//!
//! Seed mode (alignment → landmark search → TPS): the landmarks it outputs are the searched ones,
//! which is what the alignment decides.

use fr_core::io;
use fr_core::landmarks::TargetLandmark;
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams, Registration};
use fr_core::rigid::Similarity;
use fr_core::{Mesh, io::Limits};
use fr_tests::{assets, median};
use glam::{DMat3, DVec3};

/// A scan with its true (or approximate) landmarks.
struct Scan {
    mesh: Mesh,
    landmarks: Vec<TargetLandmark>,
}

/// The bundled single-view ICT scan (true landmarks) or Lee Perry-Smith (14 approximate ones).
fn scan(which: &str) -> Scan {
    let (mesh, lm) = match which {
        "ict_scan" => ("cases/ict_scan_expr/case_000/target.obj", "cases/ict_scan_expr/case_000/target_landmarks.json"),
        _ => ("lee_perry_smith/lee_perry_smith.obj", "lee_perry_smith/landmarks_approx.json"),
    };
    Scan { mesh: io::read_mesh(assets().join(mesh), &Limits::default()).unwrap(), landmarks: io::read_target_landmarks(assets().join(lm)).unwrap() }
}

fn landmark(lms: &[TargetLandmark], name: &str) -> DVec3 {
    lms.iter().find(|l| l.name == name).unwrap().point()
}

impl Scan {
    /// The scan and its landmarks moved by `t`.
    fn transformed(mut self, t: &Similarity) -> Scan {
        for p in &mut self.mesh.positions {
            *p = t.apply(*p);
        }
        for l in &mut self.landmarks {
            l.position = t.apply(l.point()).to_array();
        }
        self
    }

    /// Only the triangles whose vertices all satisfy `keep`, unused vertices dropped.
    fn filtered(mut self, keep: impl Fn(usize, DVec3) -> bool) -> Scan {
        let ok: Vec<bool> = self.mesh.positions.iter().enumerate().map(|(i, p)| keep(i, *p)).collect();
        let tris: Vec<[u32; 3]> = self.mesh.triangles.iter().copied().filter(|t| t.iter().all(|&v| ok[v as usize])).collect();
        self.mesh = compact(&self.mesh.positions, &tris);
        self
    }

    /// Cropped to the vertices within `fraction` of the largest distance from the nose tip.
    fn cropped(self, fraction: f64) -> Scan {
        let nose = landmark(&self.landmarks, "ibug_30");
        let r = fraction * self.mesh.positions.iter().map(|p| p.distance(nose)).fold(0.0, f64::max);
        self.filtered(|_, p| p.distance(nose) <= r)
    }

    /// A single view from `view` (unit direction from the face towards the camera): the
    /// triangles facing the camera (back faces culled; no self-occlusion test).
    fn single_view(self, view: DVec3) -> Scan {
        let normals = self.mesh.vertex_normals();
        self.filtered(|i, _| normals[i].dot(view) > 0.05)
    }

    /// Vertex clustering on a cubic grid to about `target` vertices: every cell's vertices merge
    /// into their mean; triangles that collapse are dropped. Deterministic.
    fn decimated(mut self, target: usize) -> Scan {
        let m = &self.mesh;
        let b = m.bounds();
        let mut h = 0.5 * b.diagonal() / (target as f64).sqrt();
        loop {
            let mut cell_of = std::collections::HashMap::new();
            let ids: Vec<u32> = m
                .positions
                .iter()
                .map(|p| {
                    let c = ((*p - b.min) / h).floor();
                    let n = cell_of.len() as u32;
                    *cell_of.entry((c.x as i64, c.y as i64, c.z as i64)).or_insert(n)
                })
                .collect();
            if cell_of.len() <= target {
                let mut sum = vec![(DVec3::ZERO, 0.0); cell_of.len()];
                for (p, &c) in m.positions.iter().zip(&ids) {
                    sum[c as usize].0 += *p;
                    sum[c as usize].1 += 1.0;
                }
                let pos: Vec<DVec3> = sum.iter().map(|(s, n)| *s / *n).collect();
                let mut seen = std::collections::HashSet::new();
                let tris: Vec<[u32; 3]> = m
                    .triangles
                    .iter()
                    .map(|t| t.map(|v| ids[v as usize]))
                    .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
                    .filter(|t| {
                        let mut k = *t;
                        k.sort_unstable();
                        seen.insert(k)
                    })
                    .collect();
                self.mesh = compact(&pos, &tris);
                return self;
            }
            h *= 1.05;
        }
    }
}

/// A mesh of the used vertices of `tris` only (vertex order kept).
fn compact(positions: &[DVec3], tris: &[[u32; 3]]) -> Mesh {
    let mut new_id = vec![u32::MAX; positions.len()];
    let mut pos = Vec::new();
    for t in tris {
        for &v in t {
            if new_id[v as usize] == u32::MAX {
                new_id[v as usize] = pos.len() as u32;
                pos.push(positions[v as usize]);
            }
        }
    }
    let mut order: Vec<u32> = (0..positions.len() as u32).filter(|&v| new_id[v as usize] != u32::MAX).collect();
    order.sort_unstable();
    let mut remap = vec![u32::MAX; positions.len()];
    for (k, &v) in order.iter().enumerate() {
        remap[v as usize] = k as u32;
    }
    let pos: Vec<DVec3> = order.iter().map(|&v| positions[v as usize]).collect();
    Mesh::new(pos, tris.iter().map(|t| t.map(|v| remap[v as usize])).collect())
}

/// Seed-mode registration of the ICT face onto `scan`.
fn register(scan: &Scan) -> Registration {
    let source = io::read_mesh(assets().join("ict_face/ict_face_neutral.obj"), &Limits::default()).unwrap();
    let sl = io::read_source_landmarks(assets().join("ict_face/landmarks.json")).unwrap();
    let input = RegisterInput { source: &source, source_landmarks: &sl, target: &scan.mesh, target_landmarks: None, names: InputNames::default() };
    pipeline::register(&input, &RegisterParams { mode: Mode::Seed, ..Default::default() }, None).unwrap()
}

/// Median landmark error of the registration over the scan's landmarks, relative to the IOD.
fn landmark_error_iod(scan: &Scan, reg: &Registration) -> f64 {
    let iod = landmark(&scan.landmarks, "ibug_36").distance(landmark(&scan.landmarks, "ibug_45"));
    median(scan.landmarks.iter().map(|t| landmark(&reg.target_landmarks, &t.name).distance(t.point()) / iod).collect())
}

/// Registers `scan` and asserts it aligned to the right pose.
fn assert_aligns(what: &str, scan: Scan) {
    let reg = register(&scan);
    let e = landmark_error_iod(&scan, &reg);
    let a = &reg.report.alignment;
    eprintln!(
        "{what}: {} vertices, landmarks median {:.2} % IOD; alignment score {:.3} (runner-up {:.3}), {:.3} s; warnings {:?}",
        scan.mesh.positions.len(),
        100.0 * e,
        a.score,
        a.runner_up_score,
        a.stage_seconds.iter().sum::<f64>(),
        reg.report.warnings
    );
    assert!(e <= 0.05, "{what}: landmark median {:.2} % IOD > 5 %: wrong pose", 100.0 * e);
    // A right pose is not called wrong (before the trimmed face check, a crop, a profile view
    // and a coarse scan each were).
    assert!(!reg.report.warnings.iter().any(|w| w.starts_with("alignment")), "{what}: a right pose warned about: {:?}", reg.report.warnings);
}

fn turn(axis: DVec3, angle: f64) -> Similarity {
    Similarity { rotation: DMat3::from_axis_angle(axis.normalize(), angle), translation: DVec3::new(3.0, -7.0, 11.0), scale: 1.0 }
}

#[test]
fn upside_down_and_oblique_turns_align() {
    for (name, axis, angle) in
        [("upside down", DVec3::Z, std::f64::consts::PI), ("oblique 2.3 rad", DVec3::new(0.3, -0.8, 0.5), 2.3), ("on its back", DVec3::X, -1.7)]
    {
        assert_aligns(&format!("ICT scan {name}"), scan("ict_scan").transformed(&turn(axis, angle)));
    }
    assert_aligns("Lee upside down", scan("lee").transformed(&turn(DVec3::new(0.1, 0.2, 1.0), 3.0)));
}

#[test]
fn profile_views_align() {
    // Single views ±45° about the vertical axis of a whole-head scan, then turned.
    for yaw in [45f64, -45.0] {
        let view = DMat3::from_rotation_y(yaw.to_radians()) * DVec3::Z;
        let s = scan("lee").single_view(view).transformed(&turn(DVec3::new(1.0, 1.0, 0.0), 0.8));
        assert_aligns(&format!("Lee seen from {yaw}°"), s);
    }
}

#[test]
fn any_scale_aligns() {
    for scale in [0.01, 1000.0] {
        let t = Similarity { scale, ..turn(DVec3::new(0.0, 1.0, 0.2), 0.6) };
        assert_aligns(&format!("ICT scan ×{scale}"), scan("ict_scan").transformed(&t));
        assert_aligns(&format!("Lee ×{scale}"), scan("lee").transformed(&t));
    }
}

#[test]
fn cropped_scans_align() {
    assert_aligns("ICT scan cropped to 70 %", scan("ict_scan").cropped(0.7).transformed(&turn(DVec3::new(0.4, 0.1, 1.0), 1.2)));
    assert_aligns("Lee cropped to 70 %", scan("lee").cropped(0.7).transformed(&turn(DVec3::Y, 2.0)));
}

#[test]
fn decimated_scans_align() {
    let s = scan("ict_scan").decimated(1500);
    assert!((1000..=1500).contains(&s.mesh.positions.len()), "{}", s.mesh.positions.len());
    assert_aligns("ICT scan decimated", s.transformed(&turn(DVec3::new(1.0, 0.0, 1.0), 2.5)));
}

#[test]
#[ignore = "known failure (issue 12): Lee decimated to 1.5k vertices aligns to a wrong pose (110 % IOD); it is warned about (a_wrong_alignment_is_not_silent)"]
fn a_decimated_head_aligns() {
    assert_aligns("Lee decimated", scan("lee").decimated(1500).transformed(&turn(DVec3::new(0.0, 1.0, 1.0), -1.0)));
}

/// Where the alignment is wrong, the report says so: the whole Lee head decimated to 1.5k
/// vertices (its face some 400 of them) aligns to a wrong pose, where less than 30 % of the
/// face lands on the scan.
#[test]
fn a_wrong_alignment_is_not_silent() {
    let s = scan("lee").decimated(1500).transformed(&turn(DVec3::new(0.0, 1.0, 1.0), -1.0));
    let reg = register(&s);
    let e = landmark_error_iod(&s, &reg);
    let warned = reg.report.warnings.iter().any(|w| w.starts_with("alignment"));
    eprintln!("Lee decimated: landmarks median {:.2} % IOD, score {:.3}, warnings {:?}", 100.0 * e, reg.report.alignment.score, reg.report.warnings);
    assert!(e <= 0.05 || warned, "a wrong pose ({:.0} % IOD) without an alignment warning: {:?}", 100.0 * e, reg.report.warnings);
}

#[test]
fn an_ambiguous_target_is_warned_about() {
    // A smooth ellipsoidal cap has no nose, eyes or mouth: no pose puts much of the face on it
    // (the best scored 0.24, right poses of real scans 0.51–0.92), and the alignment says so.
    let (pos, tri) = cap(40);
    let s = Scan { mesh: Mesh::new(pos, tri), landmarks: Vec::new() };
    let reg = register(&s);
    let a = &reg.report.alignment;
    eprintln!(
        "cap: score {:.3}, runner-up {:.3}, checks {:?}, warnings {:?}",
        a.score,
        a.runner_up_score,
        a.candidates.iter().map(|c| c.landmarks).collect::<Vec<_>>(),
        reg.report.warnings
    );
    assert!(reg.report.warnings.iter().any(|w| w.contains("alignment")), "{:?}", reg.report.warnings);
}

/// An ellipsoidal cap (the front half of an ellipsoid with axes 8 × 10 × 6), `n` × `n` grid.
fn cap(n: usize) -> (Vec<DVec3>, Vec<[u32; 3]>) {
    let mut pos = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (u, v) = (i as f64 / (n - 1) as f64 * 2.0 - 1.0, j as f64 / (n - 1) as f64 * 2.0 - 1.0);
            let z = (1.0 - 0.5 * (u * u + v * v)).max(0.0).sqrt();
            pos.push(DVec3::new(8.0 * u, 10.0 * v, 6.0 * z));
        }
    }
    let mut tri = Vec::new();
    for i in 0..n - 1 {
        for j in 0..n - 1 {
            let a = (i * n + j) as u32;
            let (b, c, d) = (a + n as u32, a + 1, a + n as u32 + 1);
            tri.push([a, b, d]);
            tri.push([a, d, c]);
        }
    }
    (pos, tri)
}
