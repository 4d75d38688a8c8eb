//! The whole `register` pipeline (cleaning, alignment, landmark search, TPS, refinement) on a
//! small fixed source cap and a small fuzzed target, with bounded sizes and iterations: the
//! result is an error or a fitted mesh with finite positions; never a panic or a hang.
//!
//! Input layout: byte 0 picks the target's kind (a perturbed copy of the source cap, or a free
//! triangle soup) and whether target landmarks are given; then vertex bytes, then triangle bytes.
#![no_main]
use fr_core::Mesh;
use fr_core::landmarks::{SourceLandmark, TargetLandmark};
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams};
use glam::DVec3;
use libfuzzer_sys::fuzz_target;

const N: usize = 9; // source grid is N × N

fn source() -> Mesh {
    let mut positions = Vec::new();
    for j in 0..N {
        for i in 0..N {
            let (x, y) = (i as f64 / (N - 1) as f64 - 0.5, j as f64 / (N - 1) as f64 - 0.5);
            positions.push(DVec3::new(x, y, 0.6 - (x * x + y * y)));
        }
    }
    let mut triangles = Vec::new();
    for j in 0..N - 1 {
        for i in 0..N - 1 {
            let a = (j * N + i) as u32;
            triangles.push([a, a + 1, a + N as u32 + 1]);
            triangles.push([a, a + N as u32 + 1, a + N as u32]);
        }
    }
    Mesh::new(positions, triangles)
}

fn small_params(mode: Mode) -> RegisterParams {
    let mut p = RegisterParams { mode, ..Default::default() };
    p.align.rotations = 4;
    p.align.scales = vec![0.8];
    p.align.coarse_points = 20;
    p.align.coarse_iterations = 2;
    p.align.keep = 1;
    p.align.fine_points = 30;
    p.align.fine_iterations = 4;
    p.alignment_icp.max_iterations = 4;
    p.landmark_search.radii = vec![0.3, 0.15];
    p.landmark_search.icp.max_iterations = 4;
    p.landmark_search.min_region_vertices = 4;
    p.landmark_search.max_region_points = 40;
    p.refine.regularization = vec![0.1];
    p.refine.control_points = 12;
    p.refine.projection_passes = 1;
    p.refine.smoothing_iterations = 1;
    p
}

fuzz_target!(|data: &[u8]| {
    let Some((&head, rest)) = data.split_first() else { return };
    let src = source();
    let src_lm: Vec<SourceLandmark> = [(0usize, "a"), (N - 1, "b"), (N * N / 2, "c"), (N * (N - 1), "d"), (N * N - 1, "e")]
        .iter()
        .map(|&(v, n)| SourceLandmark { name: n.into(), vertex: v as u32 })
        .collect();
    let coord = |b: u8| (b as i8) as f64 / 64.0;
    let target = if head & 1 == 0 {
        // Perturbed copy of the source cap, moved and scaled; a few triangles rewired.
        let shift = DVec3::new(coord(head), 0.3, -0.2);
        let mut positions: Vec<DVec3> = src.positions.iter().map(|&p| 1.7 * p + shift).collect();
        for (k, c) in rest.chunks_exact(3).take(positions.len()).enumerate() {
            positions[k] += 0.1 * DVec3::new(coord(c[0]), coord(c[1]), coord(c[2]));
        }
        let mut triangles = src.triangles.clone();
        let used = (rest.len() / 3).min(positions.len()) * 3;
        for (k, c) in rest[used..].chunks_exact(4).enumerate().take(triangles.len()) {
            let n = positions.len() as u32;
            let t = c[0] as usize % triangles.len();
            triangles[t] = [c[1] as u32 % n, c[2] as u32 % n, c[3] as u32 % n];
            let _ = k;
        }
        Mesh::new(positions, triangles)
    } else {
        // Free soup: up to 48 vertices, triangles from the remaining bytes.
        let nv = ((head >> 2) as usize % 46) + 3;
        let vbytes = rest.len().min(nv * 3);
        let positions: Vec<DVec3> = rest[..vbytes].chunks_exact(3).map(|c| DVec3::new(coord(c[0]), coord(c[1]), coord(c[2]))).collect();
        if positions.len() < 3 {
            return;
        }
        let n = positions.len() as u32;
        let triangles: Vec<[u32; 3]> = rest[vbytes..].chunks_exact(3).take(96).map(|c| [c[0] as u32 % n, c[1] as u32 % n, c[2] as u32 % n]).collect();
        Mesh::new(positions, triangles)
    };
    let given: Option<Vec<TargetLandmark>> = (head & 2 != 0).then(|| {
        src_lm
            .iter()
            .map(|l| TargetLandmark {
                name: l.name.clone(),
                position: target.positions[l.vertex as usize % target.positions.len()].to_array(),
                triangle: None,
                barycentric: None,
            })
            .collect()
    });
    let mode = if head & 4 != 0 { Mode::Seed } else { Mode::Refined };
    let input = RegisterInput {
        source: &src,
        source_landmarks: &src_lm,
        target: &target,
        target_landmarks: given.as_deref(),
        names: InputNames {
            source: "source".into(),
            source_landmarks: "source landmarks".into(),
            target: "fuzzed target".into(),
            target_landmarks: Some("given".into()),
        },
    };
    match pipeline::register(&input, &small_params(mode), None) {
        Ok(r) => {
            assert_eq!(r.fitted.positions.len(), src.positions.len());
            assert!(r.fitted.positions.iter().all(|p| p.is_finite()), "non-finite fitted position");
        }
        Err(e) => fr_fuzz::check_error(&e),
    }
});
