//! Test fixtures: a small hand-made registration folder (deterministic, independent of the
//! pipeline's evolution) and a real one made by fr-core's pipeline on the bundled ICT case.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use fr_core::Mesh;
use fr_core::landmarks::{SourceLandmark, TargetLandmark};
use fr_core::tps::Tps;
use glam::DVec3;

/// A fresh, empty folder under cargo's per-target temp dir.
pub fn fresh_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fr-viewer-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Height field over `[-1, 1]²` on an `n × n` grid, triangles counter-clockwise seen from +z.
fn grid(n: usize, f: impl Fn(f64, f64) -> DVec3) -> Mesh {
    let mut p = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let (x, y) = (-1.0 + 2.0 * i as f64 / (n - 1) as f64, -1.0 + 2.0 * j as f64 / (n - 1) as f64);
            p.push(f(x, y));
        }
    }
    let mut t = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = (j * n + i) as u32;
            let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
            t.push([a, b, d]);
            t.push([a, d, c]);
        }
    }
    Mesh::new(p, t)
}

/// A face-like bump: a dome with a nose.
fn face(x: f64, y: f64) -> f64 {
    0.6 * (-(x * x + y * y) * 1.5).exp() + 0.25 * (-(x * x * 10.0 + (y + 0.1) * (y + 0.1) * 3.0)).exp()
}

/// The scan: scaled ×1.2, moved, with a wider nose and a brow.
fn scan(x: f64, y: f64) -> DVec3 {
    let z =
        0.62 * (-(x * x + y * y) * 1.4).exp() + 0.3 * (-(x * x * 7.0 + (y + 0.1) * (y + 0.1) * 3.0)).exp() + 0.08 * (-((y - 0.45) * (y - 0.45) * 30.0)).exp();
    DVec3::new(1.2 * x + 5.0, 1.2 * y - 2.0, 1.2 * z + 1.0)
}

/// Grid parameters of the landmarks (on both grids).
const LANDMARKS: [(f64, f64); 8] = [(0.0, 0.0), (0.0, -0.5), (-0.5, 0.25), (0.5, 0.25), (-0.5, -0.5), (0.5, -0.5), (0.0, 0.5), (-0.75, 0.0)];

/// Writes the hand-made registration into `dir`: source.obj, source_landmarks.json, target.obj,
/// registered.obj (the landmark TPS of the source), landmarks_target.json, report.json.
pub fn write_small_registration(dir: &Path) {
    let n = 33;
    let source = grid(n, |x, y| DVec3::new(x, y, face(x, y)));
    let target = grid(49, scan);
    let vid = |(x, y): (f64, f64)| -> u32 {
        let i = ((x + 1.0) / 2.0 * (n - 1) as f64).round() as usize;
        let j = ((y + 1.0) / 2.0 * (n - 1) as f64).round() as usize;
        (j * n + i) as u32
    };
    let sl: Vec<SourceLandmark> = LANDMARKS.iter().enumerate().map(|(k, &g)| SourceLandmark { name: format!("lm_{k}"), vertex: vid(g) }).collect();
    let bvh = fr_core::bvh::Bvh::from_mesh(&target);
    let tl: Vec<TargetLandmark> = sl
        .iter()
        .map(|l| {
            let p = source.positions[l.vertex as usize];
            let h = bvh.closest_point(scan(p.x, p.y), f64::INFINITY).unwrap();
            TargetLandmark { name: l.name.clone(), position: h.point.to_array(), triangle: Some(h.triangle), barycentric: Some(h.barycentric.to_array()) }
        })
        .collect();
    let src_pts: Vec<DVec3> = sl.iter().map(|l| source.positions[l.vertex as usize]).collect();
    let dst: Vec<DVec3> = tl.iter().map(|l| l.point()).collect();
    let tps = Tps::fit(&src_pts, &dst, 0.0).unwrap();
    let fitted = source.with_positions(tps.warp(&source.positions));
    fr_core::io::write_obj(dir.join("source.obj"), &source, None).unwrap();
    fr_core::io::write_obj(dir.join("target.obj"), &target, None).unwrap();
    fr_core::io::write_obj(dir.join("registered.obj"), &fitted, None).unwrap();
    fr_core::io::write_source_landmarks(dir.join("source_landmarks.json"), &sl).unwrap();
    fr_core::io::write_target_landmarks(dir.join("landmarks_target.json"), &tl).unwrap();
    let lms: Vec<serde_json::Value> =
        tl.iter().enumerate().map(|(k, l)| serde_json::json!({"name": l.name, "residual_abs": 0.001 * k as f64, "confidence": 0.9, "given": k == 0})).collect();
    let report = serde_json::json!({
        "tool": "fr", "command": "register", "total_seconds": 0.25,
        "inputs": {"src": "source.obj", "tgt": "target.obj", "src_landmarks": "source_landmarks.json", "tgt_landmarks": null},
        "registration": {
            "inputs": {"source": "source.obj", "target": "target.obj", "source_landmarks": "source_landmarks.json", "target_landmarks": null},
            "params": {"mode": "seed"},
            "target_diagonal": target.bounds().diagonal(),
            "alignment": {"method": "hand-made"},
            "surface_error": {"mean": 0.001, "median": 0.0005, "p95": 0.004, "max": 0.01, "count": 900},
            "landmarks": lms,
            "timings": [{"stage": "tps", "seconds": 0.01}]
        }
    });
    fr_core::io::write_json(dir.join("report.json"), &report).unwrap();
}

/// The workspace's assets folder.
pub fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets")
}

/// UVs of a grid mesh made by `grid` with `n × n` vertices: `((x + 1) / 2, (y + 1) / 2)`, one
/// UV per vertex.
fn grid_uvs(mesh: &mut Mesh, n: usize) {
    let coords = (0..n * n).map(|k| glam::DVec2::new((k % n) as f64 / (n - 1) as f64, (k / n) as f64 / (n - 1) as f64)).collect();
    mesh.uv = Some(fr_core::UvChannel { coords, triangles: mesh.triangles.clone() });
}

/// A checkerboard texture: `cells × cells` squares of `a` and `b`.
pub fn checker(size: u32, cells: u32, a: [u8; 3], b: [u8; 3]) -> image::RgbaImage {
    image::RgbaImage::from_fn(size, size, |x, y| {
        let c = if (x * cells / size + y * cells / size).is_multiple_of(2) { a } else { b };
        image::Rgba([c[0], c[1], c[2], 255])
    })
}

/// [`write_small_registration`] with textures, as `fr register --texture` leaves it: the scan
/// with UVs and a `map_Kd` checkerboard (target.mtl, target.png), the source and the fitted mesh
/// with the source's UVs, and the synthesized texture `texture.png` (a finer checkerboard in
/// other colours, so the two are told apart).
pub fn write_small_textured_registration(dir: &Path) {
    write_small_registration(dir);
    let read = |n: &str| fr_core::io::read_mesh_default(dir.join(n)).unwrap();
    let (mut source, mut target, mut fitted) = (read("source.obj"), read("target.obj"), read("registered.obj"));
    grid_uvs(&mut source, 33);
    grid_uvs(&mut fitted, 33);
    grid_uvs(&mut target, 49);
    checker(256, 8, [230, 60, 40], [250, 230, 200]).save(dir.join("target.png")).unwrap();
    checker(256, 16, [30, 90, 220], [240, 240, 120]).save(dir.join("texture.png")).unwrap();
    let mat = |name: &str, tex: &str| fr_core::io::ObjMaterial { name: name.into(), texture_file: Some(tex.into()) };
    fr_core::io::write_obj(dir.join("target.obj"), &target, Some(&mat("scan", "target.png"))).unwrap();
    fr_core::io::write_obj(dir.join("source.obj"), &source, None).unwrap();
    fr_core::io::write_obj(dir.join("registered.obj"), &fitted, Some(&mat("fitted_face", "texture.png"))).unwrap();
}

/// Deterministic noise in [-1, 1] for grid vertex `k`.
fn noise(k: usize) -> f64 {
    let mut x = (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 29;
    (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

/// Noise amplitude of [`write_coincident_registration`]'s scan along z (scan units).
pub const COINCIDENT_NOISE: f64 = 0.01;

/// A registration whose fitted mesh lies exactly on the scan's underlying smooth surface, as a
/// fit that is not snapped onto the scan does: the scan is that surface with noise of
/// ±[`COINCIDENT_NOISE`] along z at its vertices, a round hole and a crop at +x; the fitted
/// mesh is the source grid on the smooth surface. quality.json is fr-core's
/// `quality::assess` of it (the CLI's computation).
pub fn write_coincident_registration(dir: &Path) {
    let smooth = |x: f64, y: f64| DVec3::new(1.2 * x, 1.2 * y, 1.2 * face(x, y));
    let source = grid(33, |x, y| DVec3::new(x, y, face(x, y)));
    let full = grid(65, |x, y| {
        let k = ((x + 1.0) * 32.0).round() as usize + 65 * ((y + 1.0) * 32.0).round() as usize;
        smooth(x, y) + DVec3::Z * COINCIDENT_NOISE * noise(k)
    });
    // The hole and the crop: drop the triangles whose centroid (grid units) lies in them.
    let keep = |t: &[u32; 3]| {
        let c = t.iter().map(|&v| full.positions[v as usize]).sum::<DVec3>() / 3.0 / 1.2;
        (c.x + 0.35).powi(2) + (c.y - 0.3).powi(2) > 0.2 * 0.2 && c.x < 0.7
    };
    let target = Mesh::new(full.positions.clone(), full.triangles.iter().copied().filter(keep).collect());
    let fitted = source.with_positions(source.positions.iter().map(|p| smooth(p.x, p.y)).collect());
    let sl: Vec<SourceLandmark> = [(16, 16), (16, 8), (8, 20), (24, 20)]
        .iter()
        .enumerate()
        .map(|(k, &(i, j))| SourceLandmark { name: format!("lm_{k}"), vertex: (j * 33 + i) as u32 })
        .collect();
    let tl: Vec<TargetLandmark> = sl
        .iter()
        .map(|l| TargetLandmark { name: l.name.clone(), position: fitted.positions[l.vertex as usize].to_array(), triangle: None, barycentric: None })
        .collect();
    fr_core::io::write_obj(dir.join("source.obj"), &source, None).unwrap();
    fr_core::io::write_obj(dir.join("target.obj"), &target, None).unwrap();
    fr_core::io::write_obj(dir.join("registered.obj"), &fitted, None).unwrap();
    fr_core::io::write_source_landmarks(dir.join("source_landmarks.json"), &sl).unwrap();
    fr_core::io::write_target_landmarks(dir.join("landmarks_target.json"), &tl).unwrap();
    let bvh = fr_core::bvh::Bvh::from_mesh(&target);
    let (face_normals, border) = (target.face_normals(), target.border_vertices());
    let rt = fr_core::correspondence::SurfaceTarget { mesh: &target, bvh: &bvh, face_normals: &face_normals, border: &border };
    let input = fr_core::quality::QualityInput { source: &source, fitted: &fitted.positions, pre_projection: &fitted.positions, target: &rt, landmarks: &[] };
    let params = fr_core::pipeline::RegisterParams::default();
    let quality = fr_core::quality::assess(&input, &params.refine, params.face_gate, &[]);
    fr_core::io::write_json(dir.join(fr_core::io::output::QUALITY), &quality).unwrap();
    let report = serde_json::json!({
        "tool": "fr", "command": "register", "total_seconds": 0.25,
        "inputs": {"src": "source.obj", "tgt": "target.obj", "src_landmarks": "source_landmarks.json", "tgt_landmarks": null},
        "summary": quality.summary,
        "registration": {
            "inputs": {"source": "source.obj", "target": "target.obj", "source_landmarks": "source_landmarks.json", "target_landmarks": null},
            "params": {"mode": "seed"},
            "target_diagonal": target.bounds().diagonal(),
            "alignment": {"method": "hand-made"},
            "surface_error": {"mean": 0.0, "median": 0.0, "p95": 0.0, "max": 0.0, "count": 900},
            "landmarks": [],
            "timings": [{"stage": "tps", "seconds": 0.01}]
        }
    });
    fr_core::io::write_json(dir.join("report.json"), &report).unwrap();
}
