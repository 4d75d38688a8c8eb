//! Degenerate scans: the bundled Lee Perry-Smith scan damaged the way real scans are — 10 % of
//! its triangles degenerate (repeated vertices, zero-area, slivers), 5 % of its vertices
//! duplicated (with cracks where triangles use the copies), floating noise pieces and stray
//! points, some triangles flipped, and a hole over one cheek — must register within 1.5× the
//! clean scan's error, and the report must say what was cleaned. A scan that only partly overlaps
//! the source (one half of the face) must register on the half it has, or fail clearly.
//!
//! Metrics are golden.rs's: the median landmark error against `landmarks_approx.json` in % of
//! the inter-ocular distance, and the median surface error (face-area vertices to the scan's
//! triangles, in % of D) — both measured against the *undamaged* scan, so the damaged runs are
//! judged on the same surface as the clean one.

use fr_core::bvh::Bvh;
use fr_core::io;
use fr_core::landmarks::TargetLandmark;
use fr_core::metrics;
use fr_core::pipeline::{self, InputNames, RegisterInput, RegisterParams, Registration};
use fr_core::{Mesh, clean::CleanReport};
use fr_tests::{assets, median};
use glam::DVec3;

/// A small deterministic generator (xorshift64*), so the damage is the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn scan() -> Mesh {
    io::read_mesh(assets().join("lee_perry_smith/lee_perry_smith.obj"), &io::Limits::default()).unwrap()
}

fn approx() -> Vec<TargetLandmark> {
    io::read_target_landmarks(assets().join("lee_perry_smith/landmarks_approx.json")).unwrap()
}

fn point(lms: &[TargetLandmark], n: &str) -> DVec3 {
    lms.iter().find(|l| l.name == n).unwrap().point()
}

fn register(target: &Mesh, name: &str) -> fr_core::Result<Registration> {
    register_with(target, name, &RegisterParams::default())
}

fn register_with(target: &Mesh, name: &str, params: &RegisterParams) -> fr_core::Result<Registration> {
    let source = io::read_mesh(assets().join("ict_face/ict_face_neutral.obj"), &io::Limits::default()).unwrap();
    let sl = io::read_source_landmarks(assets().join("ict_face/landmarks.json")).unwrap();
    let input = RegisterInput {
        source: &source,
        source_landmarks: &sl,
        target,
        target_landmarks: None,
        names: InputNames { target: name.into(), ..Default::default() },
    };
    pipeline::register(&input, params, None)
}

/// Landmark median (% IOD, over `names`) and surface error statistics against the clean scan (% D).
struct Measured {
    landmarks: f64,
    surface_median: f64,
    surface_mean: f64,
    surface_p95: f64,
}

impl std::fmt::Display for Measured {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "landmarks median {:.2} % IOD, surface to the clean scan: median {:.5} / mean {:.5} / p95 {:.5} % D",
            self.landmarks, self.surface_median, self.surface_mean, self.surface_p95
        )
    }
}

fn measure(reg: &Registration, clean: &Mesh, names: Option<&[&str]>) -> Measured {
    let truth = approx();
    let iod = point(&truth, "ibug_36").distance(point(&truth, "ibug_45"));
    let lm = median(
        truth
            .iter()
            .filter(|t| names.is_none_or(|ns| ns.contains(&t.name.as_str())))
            .map(|t| reg.target_landmarks.iter().find(|f| f.name == t.name).unwrap().point().distance(t.point()) / iod)
            .collect(),
    );
    let bvh = Bvh::from_mesh(clean);
    let d = clean.bounds().diagonal();
    let e = metrics::surface_error(&reg.fitted.positions, &bvh, &clean.triangles, &clean.border_vertices(), 0.02, d);
    Measured { landmarks: 100.0 * lm, surface_median: 100.0 * e.stats.median, surface_mean: 100.0 * e.stats.mean, surface_p95: 100.0 * e.stats.p95 }
}

/// What was done to the scan, to compare with the cleaning report.
#[derive(Debug, Default)]
struct Damage {
    duplicates: usize,
    repeated_vertex: usize,
    collinear: usize,
    slivers: usize,
    noise_pieces: usize,
    stray_points: usize,
    flipped: usize,
    hole_triangles: usize,
}

/// The scan with a hole over the right cheek, 5 % duplicate vertices, 10 % degenerate triangles,
/// noise pieces, stray points and 2 % of the triangles flipped.
fn damaged(clean: &Mesh) -> (Mesh, Damage) {
    let mut rng = Rng(0x5eed_f00d_1234_5678);
    let mut m = Mesh::new(clean.positions.clone(), clean.triangles.clone());
    let mut dmg = Damage::default();
    let truth = approx();
    let iod = point(&truth, "ibug_36").distance(point(&truth, "ibug_45"));

    // A hole over the right cheek: between the outer eye corner and the mouth corner, on the surface.
    let aim = 0.5 * (point(&truth, "ibug_36") + point(&truth, "ibug_48"));
    let centre = m
        .positions
        .iter()
        .filter(|p| (p.x - aim.x).hypot(p.y - aim.y) < 0.05 * iod)
        .copied()
        .max_by(|a, b| a.z.total_cmp(&b.z))
        .expect("the cheek is on the scan");
    let r = 0.15 * iod;
    let before = m.triangles.len();
    let pos = m.positions.clone();
    m.triangles.retain(|t| t.iter().all(|&v| pos[v as usize].distance(centre) > r));
    dmg.hole_triangles = before - m.triangles.len();

    // 5 % duplicate vertices: a copy of the vertex, used by every other triangle around it (a crack).
    let n = m.positions.len();
    let mut incident: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (f, t) in m.triangles.iter().enumerate() {
        for &v in t {
            incident[v as usize].push(f);
        }
    }
    let mut chosen = vec![false; n];
    while dmg.duplicates < n.div_ceil(20) {
        let v = rng.below(n);
        if chosen[v] || incident[v].len() < 2 {
            continue;
        }
        chosen[v] = true;
        let copy = m.positions.len() as u32;
        m.positions.push(m.positions[v]);
        for &f in incident[v].iter().skip(1).step_by(2) {
            for c in m.triangles[f].iter_mut() {
                if *c == v as u32 {
                    *c = copy;
                }
            }
        }
        dmg.duplicates += 1;
    }

    // Flip 2 % of the triangles (a triangle drawn twice is flipped back).
    let mut flipped = vec![false; m.triangles.len()];
    for _ in 0..m.triangles.len() / 50 {
        let f = rng.below(m.triangles.len());
        m.triangles[f].swap(1, 2);
        flipped[f] = !flipped[f];
    }
    dmg.flipped = flipped.iter().filter(|&&f| f).count();

    // Noise: 30 small floating tetrahedra and 200 stray points around the head.
    let b = clean.bounds();
    let size = b.size();
    let d = b.diagonal();
    for _ in 0..30 {
        let c = b.min + DVec3::new(rng.unit(), rng.unit(), rng.unit()) * size;
        let s = 0.004 * d;
        let k = m.positions.len() as u32;
        m.positions.extend([c, c + DVec3::X * s, c + DVec3::Y * s, c + DVec3::Z * s]);
        m.triangles.extend([[k, k + 2, k + 1], [k, k + 1, k + 3], [k, k + 3, k + 2], [k + 1, k + 2, k + 3]]);
        dmg.noise_pieces += 1;
    }
    for _ in 0..200 {
        m.positions.push(b.min + DVec3::new(rng.unit(), rng.unit(), rng.unit()) * size);
        dmg.stray_points += 1;
    }

    // 10 % degenerate triangles: repeated vertices, zero-area (a vertex in the middle of an
    // edge) and slivers (just off the edge).
    let good = m.triangles.len();
    let want = good / 9; // want / (good + want) = 10 %
    let normals = clean.vertex_normals();
    let mut used_edges = std::collections::HashSet::new();
    let mut k = 0;
    while k < want {
        let t = m.triangles[rng.below(good)];
        let (a, bb) = (t[0], t[1]);
        // One degenerate triangle per edge, so no two of them coincide.
        if !used_edges.insert((a.min(bb), a.max(bb))) {
            continue;
        }
        k += 1;
        match k % 3 {
            0 => {
                m.triangles.push([a, a, bb]);
                dmg.repeated_vertex += 1;
            }
            1 => {
                let mid = m.positions.len() as u32;
                let (pa, pb) = (m.positions[a as usize], m.positions[bb as usize]);
                m.positions.push(pa + 0.5 * (pb - pa));
                m.triangles.push([a, mid, bb]);
                dmg.collinear += 1;
            }
            _ => {
                let off = m.positions.len() as u32;
                let (pa, pb) = (m.positions[a as usize], m.positions[bb as usize]);
                let nrm = normals.get(a as usize).copied().unwrap_or(DVec3::Z);
                m.positions.push(pa + 0.5 * (pb - pa) + 1e-4 * pa.distance(pb) * nrm);
                m.triangles.push([a, bb, off]);
                dmg.slivers += 1;
            }
        }
    }
    (m, dmg)
}

fn summary(r: &CleanReport) -> String {
    format!(
        "merged {}, repeated-vertex {}, zero-area {}, slivers {}, duplicate triangles {}, pieces {} (dropped {} with {} triangles), unreferenced {}, flipped {}, holes {}, non-manifold edges {}",
        r.merged_vertices,
        r.repeated_vertex_triangles,
        r.zero_area_triangles,
        r.sliver_triangles,
        r.duplicate_triangles,
        r.pieces,
        r.dropped_pieces,
        r.dropped_piece_triangles,
        r.unreferenced_vertices,
        r.flipped_triangles,
        r.holes,
        r.non_manifold_edges
    )
}

#[test]
fn a_damaged_scan_registers_within_1_5_times_the_clean_error_and_the_report_says_what_was_cleaned() {
    let clean = scan();
    let reg_clean = register(&clean, "clean scan").unwrap();
    let mc = measure(&reg_clean, &clean, None);
    let rc = &reg_clean.report.cleaning;
    eprintln!("clean scan: {mc}; cleaning: {}", summary(rc));

    let (bad, dmg) = damaged(&clean);
    let degenerate = dmg.repeated_vertex + dmg.collinear + dmg.slivers;
    eprintln!(
        "damage: {} of {} triangles degenerate ({:.1} %), {} of {} vertices duplicated ({:.1} %), {:?}",
        degenerate,
        bad.triangles.len(),
        100.0 * degenerate as f64 / bad.triangles.len() as f64,
        dmg.duplicates,
        clean.positions.len(),
        100.0 * dmg.duplicates as f64 / clean.positions.len() as f64,
        dmg
    );
    assert!(degenerate as f64 >= 0.099 * bad.triangles.len() as f64);
    assert!(dmg.duplicates as f64 >= 0.0499 * clean.positions.len() as f64);
    let reg = register(&bad, "damaged scan").unwrap();
    let m = measure(&reg, &clean, None);
    let r = &reg.report.cleaning;
    eprintln!(
        "damaged scan: {m} (landmarks {:.2}×, surface mean {:.2}× clean); cleaning: {}",
        m.landmarks / mc.landmarks,
        m.surface_mean / mc.surface_mean,
        summary(r)
    );

    // The report says what was cleaned (beyond what the clean scan itself needed).
    assert_eq!(r.merged_vertices - rc.merged_vertices, dmg.duplicates, "{r:?}");
    assert_eq!(r.repeated_vertex_triangles - rc.repeated_vertex_triangles, dmg.repeated_vertex, "{r:?}");
    assert_eq!(
        (r.zero_area_triangles + r.sliver_triangles + r.duplicate_triangles) - (rc.zero_area_triangles + rc.sliver_triangles + rc.duplicate_triangles),
        dmg.collinear + dmg.slivers,
        "{r:?}"
    );
    assert_eq!(r.dropped_pieces - rc.dropped_pieces, dmg.noise_pieces, "{r:?}");
    assert!(r.unreferenced_vertices >= dmg.stray_points + dmg.collinear + dmg.slivers + 4 * dmg.noise_pieces, "{r:?}");
    assert_eq!(r.flipped_triangles - rc.flipped_triangles, dmg.flipped, "{r:?}");
    assert!(r.holes > rc.holes, "the cheek hole must be reported: {r:?}");
    assert_eq!(r.output_triangles, clean.triangles.len() - dmg.hole_triangles - (rc.input_triangles - rc.output_triangles), "{r:?}");

    // For comparison only: the same damaged scan without the cleaning step.
    let mut raw = RegisterParams::default();
    raw.clean.enabled = false;
    match register_with(&bad, "damaged scan, not cleaned", &raw) {
        Ok(u) => eprintln!("damaged scan without cleaning: {}", measure(&u, &clean, None)),
        Err(e) => eprintln!("damaged scan without cleaning: fails: {e}"),
    }

    assert!(m.landmarks <= 1.5 * mc.landmarks, "landmark error {:.2} % IOD > 1.5 × clean {:.2}", m.landmarks, mc.landmarks);
    assert!(m.surface_mean <= 1.5 * mc.surface_mean, "surface error mean {:.5} % D > 1.5 × clean {:.5}", m.surface_mean, mc.surface_mean);
}

#[test]
fn a_scan_of_half_the_face_registers_on_that_half() {
    // Keep the scan's right half (x below the nose line + 10 % IOD): the source overlaps it only
    // partly. The landmarks on that half must still be found.
    let clean = scan();
    let truth = approx();
    let iod = point(&truth, "ibug_36").distance(point(&truth, "ibug_45"));
    let cut = point(&truth, "ibug_30").x + 0.1 * iod;
    let mut half = Mesh::new(clean.positions.clone(), clean.triangles.clone());
    half.triangles.retain(|t| t.iter().all(|&v| clean.positions[v as usize].x < cut));
    let right: Vec<&str> = truth.iter().filter(|t| t.point().x < cut - 0.05 * iod).map(|t| t.name.as_str()).collect();
    assert!(right.len() >= 4, "{right:?}");

    let reg_clean = register(&clean, "clean scan").unwrap();
    let mc = measure(&reg_clean, &clean, Some(&right));
    match register(&half, "half scan") {
        Ok(reg) => {
            let m = measure(&reg, &clean, Some(&right));
            eprintln!(
                "half scan ({} of {} triangles), {} landmarks on its half: {m}; whole scan: {mc}; {} face-area vertices (whole {}), cleaning: {}",
                half.triangles.len(),
                clean.triangles.len(),
                right.len(),
                reg.report.surface_error.count,
                reg_clean.report.surface_error.count,
                summary(&reg.report.cleaning)
            );
            // The report shows the partial overlap: a smaller face area.
            assert!(reg.report.surface_error.count < reg_clean.report.surface_error.count);
            assert!(m.landmarks <= 1.5 * mc.landmarks, "landmarks on the scanned half: {:.2} % IOD > 1.5 × whole scan {:.2}", m.landmarks, mc.landmarks);
        }
        Err(e) => {
            // Failing is allowed only with a message naming the scan.
            let msg = e.to_string();
            eprintln!("half scan: {msg}");
            assert!(msg.contains("half scan"), "{msg}");
        }
    }
}
