//! Golden tests: every bundled synthetic case registered and measured against its ground truth
//! (`gt_registered.obj`), plus the real ICT → Lee Perry-Smith pair.
//!
//! Definitions (the registration issue's): D = the target's bounding-box diagonal; IOD = distance
//! between the true outer eye corners (iBUG 36 and 45); correspondence error = ‖registered vertex
//! i − gt vertex i‖ over the covered vertices of `gt.json`; surface error = distance from each
//! face-area vertex to the target's triangles; landmark error = ‖found − true‖ per landmark.
//! Thresholds are the acceptance figures; the ground truth itself measures 0.02–0.03 % D
//! (remeshed) and 0.05–0.06 % D (scans) surface error, from re-triangulation and scan noise.

use fr_core::io;
use fr_core::landmarks::TargetLandmark;
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams, Registration};
use fr_tests::{Case, assets, cases, median, register};

fn iod(lms: &[TargetLandmark]) -> f64 {
    let p = |n: &str| lms.iter().find(|l| l.name == n).unwrap().point();
    p("ibug_36").distance(p("ibug_45"))
}

struct Measured {
    landmark_iod: f64,
    correspondence_d: f64,
    surface_d: f64,
    /// Median distance of the face-area vertices of the ground-truth placement to the target (the
    /// floor set by re-triangulation and noise), relative to D.
    gt_surface_d: f64,
    /// Worst distance of a given landmark's vertex to its given position, relative to IOD.
    given_landmark_iod: f64,
}

fn measure(case: &Case, reg: &Registration) -> Measured {
    let gt = io::read_mesh(case.dir.join("gt_registered.obj"), &io::Limits::default()).unwrap();
    let gt_json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(case.dir.join("gt.json")).unwrap()).unwrap();
    let covered: Vec<usize> = gt_json["covered_source_vertices"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let target = io::read_mesh(case.dir.join("target.obj"), &io::Limits::default()).unwrap();
    let d = target.bounds().diagonal();
    let corr = median(covered.iter().map(|&i| reg.fitted.positions[i].distance(gt.positions[i])).collect());
    let truth = io::read_target_landmarks(case.dir.join("target_landmarks.json")).unwrap();
    let iod = iod(&truth);
    let lm_err = median(reg.target_landmarks.iter().map(|f| truth.iter().find(|t| t.name == f.name).unwrap().point().distance(f.point())).collect());
    let given =
        reg.report.landmarks.iter().filter(|m| m.given).map(|m| reg.fitted.positions[m.vertex as usize].distance(m.target.point()) / iod).fold(0.0, f64::max);
    let bvh = fr_core::bvh::Bvh::from_mesh(&target);
    let floor = fr_core::metrics::surface_error(&gt.positions, &bvh, &target.triangles, &target.border_vertices(), 0.02, d).stats.median;
    Measured {
        landmark_iod: lm_err / iod,
        correspondence_d: corr / d,
        surface_d: reg.report.surface_error.median,
        gt_surface_d: floor,
        given_landmark_iod: given,
    }
}

/// The limits (fully automatic, refined, with the built-in prior): landmarks ≤ 2.5 % IOD
/// median, correspondence ≤ 0.30 % D median, and the fitted face no farther from the scan than
/// 1.25× the ground-truth placement is (the fit must lie on the surface, not copy its noise or
/// fall short of it), better than the document's seed (landmarks + TPS) on both.
#[test]
fn automatic_registration_meets_the_golden_figures() {
    let src = assets().join("ict_face/ict_face_neutral.obj");
    let src_lm = assets().join("ict_face/landmarks.json");
    let mut failures = Vec::new();
    for case in cases() {
        let refined = register(&src, &src_lm, &case.dir.join("target.obj"), None, Mode::Refined);
        let seed = register(&src, &src_lm, &case.dir.join("target.obj"), None, Mode::Seed);
        let (m, s) = (measure(&case, &refined), measure(&case, &seed));
        eprintln!(
            "{:32} auto: landmark {:.2} % IOD, correspondence {:.3} % D (seed {:.3}), surface {:.4} % D (seed {:.4}, truth {:.4})",
            case.name,
            100.0 * m.landmark_iod,
            100.0 * m.correspondence_d,
            100.0 * s.correspondence_d,
            100.0 * m.surface_d,
            100.0 * s.surface_d,
            100.0 * m.gt_surface_d
        );
        if m.landmark_iod > 0.025 {
            failures.push(format!("{}: landmark error {:.2} % IOD > 2.5 %", case.name, 100.0 * m.landmark_iod));
        }
        if m.correspondence_d > 0.003 {
            failures.push(format!("{}: correspondence {:.3} % D > 0.30 %", case.name, 100.0 * m.correspondence_d));
        }
        if m.surface_d > 1.25 * m.gt_surface_d {
            failures.push(format!("{}: surface {:.4} % D > 1.25 × the truth's {:.4} %", case.name, 100.0 * m.surface_d, 100.0 * m.gt_surface_d));
        }
        if !(m.surface_d < s.surface_d && m.correspondence_d < s.correspondence_d) {
            failures.push(format!("{}: refined does not beat seed", case.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// With the true landmarks given: the refinement improves on the landmark-only TPS it starts
/// from (never worse), correspondence ≤ 0.20 % D median, and the given landmarks' vertices end
/// within 0.5 % IOD of where they were given (the refinement does not drag them).
#[test]
fn registration_with_target_landmarks_meets_the_golden_figures() {
    let src = assets().join("ict_face/ict_face_neutral.obj");
    let src_lm = assets().join("ict_face/landmarks.json");
    let mut failures = Vec::new();
    for case in cases() {
        let lm = case.dir.join("target_landmarks.json");
        let reg = register(&src, &src_lm, &case.dir.join("target.obj"), Some(&lm), Mode::Refined);
        let seed = register(&src, &src_lm, &case.dir.join("target.obj"), Some(&lm), Mode::Seed);
        let (m, s) = (measure(&case, &reg), measure(&case, &seed));
        eprintln!(
            "{:32} with landmarks: correspondence {:.3} % D (seed {:.3}), surface {:.4} % D (truth {:.4}), given landmarks within {:.3} % IOD",
            case.name,
            100.0 * m.correspondence_d,
            100.0 * s.correspondence_d,
            100.0 * m.surface_d,
            100.0 * m.gt_surface_d,
            100.0 * m.given_landmark_iod
        );
        if m.correspondence_d > 0.002 {
            failures.push(format!("{}: correspondence {:.3} % D > 0.20 %", case.name, 100.0 * m.correspondence_d));
        }
        if m.correspondence_d > s.correspondence_d {
            failures.push(format!(
                "{}: refined {:.3} % D worse than the landmark TPS {:.3}",
                case.name,
                100.0 * m.correspondence_d,
                100.0 * s.correspondence_d
            ));
        }
        if m.given_landmark_iod > 0.005 {
            failures.push(format!("{}: a given landmark's vertex ends {:.3} % IOD from its position > 0.5 %", case.name, 100.0 * m.given_landmark_iod));
        }
        if m.surface_d > 1.25 * m.gt_surface_d {
            failures.push(format!("{}: surface {:.4} % D > 1.25 × the truth's {:.4} %", case.name, 100.0 * m.surface_d, 100.0 * m.gt_surface_d));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn ict_onto_lee_perry_smith_automatically() {
    // Without a basis, and with fr's default (the built-in face prior).
    let dir = assets().join("lee_perry_smith");
    let approx = io::read_target_landmarks(dir.join("landmarks_approx.json")).unwrap();
    let iod = iod(&approx);
    for (what, basis) in [("no basis", fr_tests::Basis::None), ("the built-in prior", fr_tests::Basis::Prior)] {
        let reg = fr_tests::register_as(
            &assets().join("ict_face/ict_face_neutral.obj"),
            &assets().join("ict_face/landmarks.json"),
            &dir.join("lee_perry_smith.obj"),
            None,
            basis,
            Mode::Refined,
        );
        let errs: Vec<f64> = approx.iter().map(|a| reg.target_landmarks.iter().find(|f| f.name == a.name).unwrap().point().distance(a.point()) / iod).collect();
        let lm = median(errs.clone());
        let e = &reg.report.surface_error;
        eprintln!(
            "ICT → Lee ({what}): 14 approximate landmarks median {:.2} % IOD (max {:.2}), surface median {:.4} mean {:.4} p95 {:.4} % D over {} vertices",
            100.0 * lm,
            100.0 * errs.iter().cloned().fold(0.0, f64::max),
            100.0 * e.median,
            100.0 * e.mean,
            100.0 * e.p95,
            e.count
        );
        // The approximate landmarks are ±2–3 mm (≈ 3–5 % IOD) themselves: 6 % is the
        // registration issue's limit (the correspondence issue's 3.5 % is not met yet: 3.6 %).
        assert!(lm <= 0.06, "{what}: landmark median {:.2} % IOD", 100.0 * lm);
        assert!(e.median <= 0.001, "surface median {:.4} % D", 100.0 * e.median);
        assert!(e.count > 5000, "face area too small: {}", e.count);
    }
}

#[test]
fn lee_perry_smith_in_any_unit_and_pose() {
    // The same scan turned about an oblique axis by 2.3 rad, scaled ×1000 (as if in mm) and
    // moved: the automatic alignment must not care.
    let dir = assets().join("lee_perry_smith");
    let mut target = io::read_mesh(dir.join("lee_perry_smith.obj"), &io::Limits::default()).unwrap();
    let t = fr_core::rigid::Similarity {
        rotation: glam::DMat3::from_axis_angle(glam::DVec3::new(0.3, -0.8, 0.5).normalize(), 2.3),
        translation: glam::DVec3::new(120.0, -4000.0, 75.0),
        scale: 1000.0,
    };
    for p in &mut target.positions {
        *p = t.apply(*p);
    }
    let source = io::read_mesh(assets().join("ict_face/ict_face_neutral.obj"), &io::Limits::default()).unwrap();
    let sl = io::read_source_landmarks(assets().join("ict_face/landmarks.json")).unwrap();
    let input = RegisterInput { source: &source, source_landmarks: &sl, target: &target, target_landmarks: None, names: InputNames::default() };
    let reg = pipeline::register(&input, &RegisterParams::default(), None).unwrap();
    let approx: Vec<TargetLandmark> = io::read_target_landmarks(dir.join("landmarks_approx.json"))
        .unwrap()
        .into_iter()
        .map(|mut l| {
            l.position = t.apply(l.point()).to_array();
            l
        })
        .collect();
    let iod = iod(&approx);
    let lm = median(approx.iter().map(|a| reg.target_landmarks.iter().find(|f| f.name == a.name).unwrap().point().distance(a.point()) / iod).collect());
    eprintln!("Lee turned, ×1000: landmarks median {:.2} % IOD, surface median {:.4} % D", 100.0 * lm, 100.0 * reg.report.surface_error.median);
    assert!(lm <= 0.06, "landmark median {:.2} % IOD", 100.0 * lm);
    assert!(reg.report.surface_error.median <= 0.001);
}
