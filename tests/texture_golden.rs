//! Golden tests of texture transfer on every bundled synthetic case, and a software render of the
//! textured ICT → Lee Perry-Smith fit.
//!
//! Measure (the texture issue's): synthesize the texture in the source's UV layout at the size of
//! `gt_source_texture.png` (512²) with default parameters; evaluate the texels of source UV
//! triangles whose three vertices are all covered (`gt.json`'s `covered_source_vertices`);
//! **mean absolute colour error** = mean over the evaluated texels that fr marks covered of the
//! mean over R, G, B of |fr − gt| (0–255); **coverage** = texels fr marks covered / texels
//! evaluated. The mean over *all* evaluated texels (uncovered ones with the colour fr's fill gave
//! them) is printed too. Limits: with `gt_registered.obj` as the fitted model mean ≤ 5 and
//! coverage ≥ 98 %; with fr's own automatic registration mean ≤ 8 and coverage ≥ 95 %, met when
//! the ICT face's shape basis is fitted first (`--src-basis`: identity modes + blendshapes; the
//! cases are generated from this same model). Without a basis the registration's tangential
//! sliding (correspondence median 0.27–0.76 % D) gives means of 9–15 on this high-frequency
//! checker texture: a regression guard at that level runs too.

// `!(x <= limit)` is deliberate: a NaN figure fails.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::too_many_arguments, clippy::needless_range_loop)]

use std::path::Path;

use fr_core::Mesh;
use fr_core::io;
use fr_core::pipeline::Mode;
use fr_core::texture::{self, TexelState, TextureParams, TextureTarget};
use fr_tests::{Case, assets, cases, register, source};
use glam::{DVec2, DVec3};
use image::RgbaImage;

struct Measured {
    mean: f64,
    mean_covered: f64,
    coverage: f64,
    evaluated: usize,
    seconds: f64,
}

fn measure(dir: &Path, fitted: &Mesh) -> Measured {
    let target = io::read_mesh_default(dir.join("target.obj")).unwrap();
    let tex = io::load_texture_default(target.texture.as_ref().unwrap()).unwrap();
    let gt = image::open(dir.join("gt_source_texture.png")).unwrap().into_rgba8();
    let gt_json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
    let mut covered = vec![false; fitted.positions.len()];
    for v in gt_json["covered_source_vertices"].as_array().unwrap() {
        covered[v.as_u64().unwrap() as usize] = true;
    }
    let tt = TextureTarget::new(&target, "target.obj").unwrap();
    let params = TextureParams { width: gt.width(), height: gt.height(), ..Default::default() };
    let s = texture::synthesize_texture(fitted, &tt, &tex, None, &params).unwrap();
    let (mut sum, mut sum_cov, mut n, mut n_cov) = (0.0, 0.0, 0usize, 0usize);
    for (i, &f) in s.owner.iter().enumerate() {
        if f == u32::MAX || !fitted.triangles[f as usize].iter().all(|&v| covered[v as usize]) {
            continue;
        }
        let (a, b) = (&s.image.as_raw()[4 * i..4 * i + 3], &gt.as_raw()[4 * i..4 * i + 3]);
        let e = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / 3.0;
        sum += e;
        n += 1;
        if s.states[i] == TexelState::Covered {
            sum_cov += e;
            n_cov += 1;
        }
    }
    Measured {
        mean: sum / n as f64,
        mean_covered: sum_cov / n_cov.max(1) as f64,
        coverage: n_cov as f64 / n as f64,
        evaluated: n,
        seconds: s.report.total_seconds,
    }
}

#[test]
fn texture_from_ground_truth_placement_meets_the_golden_figures() {
    let mut failures = Vec::new();
    for Case { name, dir, .. } in cases() {
        // gt_registered.obj has the source's vertices and triangles; the UVs are the source's.
        let gt = io::read_mesh_default(dir.join("gt_registered.obj")).unwrap();
        let source = io::read_mesh_default(source().0).unwrap();
        assert_eq!(gt.triangles, source.triangles);
        let fitted = source.with_positions(gt.positions);
        let m = measure(&dir, &fitted);
        eprintln!(
            "{name:32} gt placement: mean error {:.2} (all evaluated texels {:.2}), coverage {:.2} % of {} texels, synthesis {:.3} s",
            m.mean_covered,
            m.mean,
            100.0 * m.coverage,
            m.evaluated,
            m.seconds
        );
        if !(m.mean_covered <= 5.0) {
            failures.push(format!("{name}: mean error {:.2} > 5", m.mean_covered));
        }
        if !(m.mean <= 5.5) {
            failures.push(format!("{name}: mean error over all evaluated texels {:.2} > 5.5", m.mean));
        }
        if !(m.coverage >= 0.98) {
            failures.push(format!("{name}: coverage {:.2} % < 98 %", 100.0 * m.coverage));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Registers every case automatically (with the source's shape basis `basis`, or none) and checks
/// the texture against `max_mean` / `min_coverage`.
fn automatic(basis: &[std::path::PathBuf], max_mean: f64, min_coverage: f64) {
    let (src, src_lm) = source();
    let mut failures = Vec::new();
    for Case { name, dir, .. } in cases() {
        let fitted = fr_tests::register_with_basis(&src, &src_lm, &dir.join("target.obj"), None, basis, Mode::Refined).fitted;
        let m = measure(&dir, &fitted);
        let gt = io::read_mesh_default(dir.join("gt_registered.obj")).unwrap();
        let d = io::read_mesh_default(dir.join("target.obj")).unwrap().bounds().diagonal();
        let mut e: Vec<f64> = gt.positions.iter().zip(&fitted.positions).map(|(a, b)| a.distance(*b) / d).collect();
        e.sort_by(f64::total_cmp);
        eprintln!(
            "{name:32} automatic registration ({} basis files): mean error {:.2} (all evaluated texels {:.2}), coverage {:.2} % of {} texels; \
             registration correspondence median {:.3} % D, p90 {:.3} % D",
            basis.len(),
            m.mean_covered,
            m.mean,
            100.0 * m.coverage,
            m.evaluated,
            100.0 * e[e.len() / 2],
            100.0 * e[e.len() * 9 / 10]
        );
        if !(m.mean_covered <= max_mean) {
            failures.push(format!("{name}: mean error {:.2} > {max_mean}", m.mean_covered));
        }
        if !(m.coverage >= min_coverage) {
            failures.push(format!("{name}: coverage {:.2} % < {} %", 100.0 * m.coverage, 100.0 * min_coverage));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The acceptance figures for fr's own automatic registration (mean ≤ 8, coverage ≥ 95 %),
/// with the ICT face's shape basis fitted first (`fr register --src-basis`). The cases are made
/// from this same model, so the basis can represent them exactly; the figures are 4.8–7.8.
#[test]
fn texture_from_automatic_registration_meets_the_golden_figures() {
    automatic(&fr_tests::ict_basis(), 8.0, 0.95);
}

/// Without a basis the registration's tangential sliding (correspondence median 0.27–0.76 % D)
/// gives means of 9.0–15.2 on this high-frequency texture: a regression guard at that level.
#[test]
fn texture_from_automatic_registration_without_basis_regression_guard() {
    automatic(&[], 16.0, 0.95);
}

// ---------------------------------------------------------------------------------------------
// Software render of the textured fit.

/// A tiny z-buffered rasteriser: orthographic view along −z after rotating the mesh by `yaw`
/// about the vertical axis through `center`; texture sampled bilinearly (per pixel, from the
/// corners' UVs); Lambert shading from a light at the viewer.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<[u8; 3]>,
    depth: Vec<f64>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas { w, h, rgb: vec![[40, 40, 48]; w * h], depth: vec![f64::NEG_INFINITY; w * h] }
    }

    fn draw(&mut self, mesh: &Mesh, tex: &RgbaImage, center: DVec3, half_extent: f64, yaw: f64, x_off: usize, panel_w: usize) {
        let (s, c) = yaw.sin_cos();
        let rot = |p: DVec3| {
            let q = p - center;
            DVec3::new(c * q.x + s * q.z, q.y, -s * q.x + c * q.z)
        };
        let scale = 0.5 * panel_w.min(self.h) as f64 / half_extent;
        let to_px = |q: DVec3| DVec2::new(x_off as f64 + 0.5 * panel_w as f64 + q.x * scale, 0.5 * self.h as f64 - q.y * scale);
        let uv = mesh.uv.as_ref().unwrap();
        let normals: Vec<DVec3> = mesh.vertex_normals().into_iter().map(rot).collect();
        let light = DVec3::new(0.3, 0.4, 1.0).normalize();
        for (f, t) in mesh.triangles.iter().enumerate() {
            let q = t.map(|i| rot(mesh.positions[i as usize]));
            let p = q.map(to_px);
            let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let fn_ = (q[1] - q[0]).cross(q[2] - q[0]);
            if fn_.z <= 0.0 {
                continue; // back face
            }
            let lo = p[0].min(p[1]).min(p[2]).floor().max(DVec2::ZERO);
            let hi = p[0].max(p[1]).max(p[2]).ceil().min(DVec2::new(self.w as f64 - 1.0, self.h as f64 - 1.0));
            let uvs = uv.triangles[f].map(|i| uv.coords[i as usize]);
            let ns = t.map(|i| normals[i as usize]);
            for y in lo.y as usize..=hi.y as usize {
                for x in lo.x as usize..=hi.x as usize {
                    let pc = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                    let w0 = (p[1] - pc).perp_dot(p[2] - pc) / area;
                    let w1 = (p[2] - pc).perp_dot(p[0] - pc) / area;
                    let w2 = 1.0 - w0 - w1;
                    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                        continue;
                    }
                    let z = w0 * q[0].z + w1 * q[1].z + w2 * q[2].z;
                    let i = y * self.w + x;
                    if z <= self.depth[i] {
                        continue;
                    }
                    self.depth[i] = z;
                    let t = w0 * uvs[0] + w1 * uvs[1] + w2 * uvs[2];
                    let col = bilinear(tex, t);
                    let n = (w0 * ns[0] + w1 * ns[1] + w2 * ns[2]).normalize_or_zero();
                    let shade = 0.6 + 0.55 * n.dot(light).max(0.0);
                    self.rgb[i] = [0, 1, 2].map(|k| (col[k] * shade).round().clamp(0.0, 255.0) as u8);
                }
            }
        }
    }

    fn into_image(self) -> image::RgbImage {
        image::RgbImage::from_raw(self.w as u32, self.h as u32, self.rgb.into_iter().flatten().collect()).unwrap()
    }
}

fn bilinear(tex: &RgbaImage, uv: DVec2) -> [f64; 3] {
    let (w, h) = (tex.width() as i64, tex.height() as i64);
    let x = uv.x * w as f64 - 0.5;
    let y = (1.0 - uv.y) * h as f64 - 0.5;
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let mut out = [0.0; 3];
    for (dx, dy, wt) in [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)] {
        let p = tex.get_pixel((x0 + dx).clamp(0, w - 1) as u32, (y0 + dy).clamp(0, h - 1) as u32);
        for k in 0..3 {
            out[k] += wt * p.0[k] as f64;
        }
    }
    out
}

/// Box-filtered half-size copies down to `levels` below the original: what a mip-mapped viewer
/// samples from far away. Unpadded black texels would bleed into every level.
fn mip(tex: &RgbaImage, levels: u32) -> RgbaImage {
    let mut t = tex.clone();
    for _ in 0..levels {
        t = image::imageops::resize(&t, t.width() / 2, t.height() / 2, image::imageops::FilterType::Triangle);
    }
    t
}

/// Registers ICT onto Lee Perry-Smith, synthesizes its texture at 2048², and renders the textured
/// fit (front, three-quarter, front from mip level 3) beside the scan itself:
/// `target/texture_render/ict_on_lee.png`. Checks that the face area is covered, that the render
/// has no black pixels on the face, and that the texture has no transparent texel adjacent to a
/// layout texel (padding in place).
#[test]
fn ict_onto_lee_perry_smith_textured_render() {
    let (src, src_lm) = source();
    let lee_dir = assets().join("lee_perry_smith");
    let fitted = register(&src, &src_lm, &lee_dir.join("lee_perry_smith.obj"), None, Mode::Refined).fitted;
    let lee = io::read_mesh_default(lee_dir.join("lee_perry_smith.obj")).unwrap();
    let lee_tex = io::load_texture_default(lee.texture.as_ref().unwrap()).unwrap();
    let tt = TextureTarget::new(&lee, "lee_perry_smith.obj").unwrap();
    let s = texture::synthesize_texture(&fitted, &tt, &lee_tex, None, &TextureParams::default()).unwrap();
    let r = &s.report;
    eprintln!(
        "ICT → Lee 2048²: {} layout texels, {:.2} % covered, {} filled, {} padded; cast {:.3} s, fill {:.3} s, total {:.3} s",
        r.layout_texels,
        100.0 * r.texel_hit_rate,
        r.filled_texels,
        r.padded_texels,
        r.cast_seconds,
        r.fill_seconds,
        r.total_seconds
    );
    let v = texture::transfer_vertex_uvs(&fitted, &tt, &Default::default()).unwrap();
    eprintln!("ICT → Lee per-vertex UV transfer: hit rate {:.2} % of {} vertices", 100.0 * v.hit_rate, fitted.positions.len());
    assert!(r.texel_hit_rate > 0.9, "texel hit rate {:.3}", r.texel_hit_rate);
    assert!(v.hit_rate > 0.9, "vertex hit rate {:.3}", v.hit_rate);

    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/texture_render");
    std::fs::create_dir_all(&out).unwrap();
    io::save_png(out.join("ict_on_lee_texture.png"), &s.image).unwrap();
    io::save_png(out.join("ict_on_lee_coverage.png"), &s.coverage).unwrap();

    let b = fitted.bounds();
    let (center, half) = (b.center(), 0.55 * b.size().max_element());
    let panel = 480;
    let mut canvas = Canvas::new(4 * panel, panel);
    canvas.draw(&fitted, &s.image, center, half, 0.0, 0, panel);
    canvas.draw(&fitted, &s.image, center, half, 35f64.to_radians(), panel, panel);
    canvas.draw(&fitted, &mip(&s.image, 3), center, half, 0.0, 2 * panel, panel);
    canvas.draw(&lee, &lee_tex, center, half, 0.0, 3 * panel, panel);
    // Black pixels on the fitted face (drawn pixels of the first three panels).
    let mut black = 0;
    let mut drawn = 0;
    for y in 0..panel {
        for x in 0..3 * panel {
            let i = y * 4 * panel + x;
            if canvas.depth[i] > f64::NEG_INFINITY {
                drawn += 1;
                if canvas.rgb[i].iter().all(|&c| c < 12) {
                    black += 1;
                }
            }
        }
    }
    let path = out.join("ict_on_lee.png");
    canvas.into_image().save(&path).unwrap();
    eprintln!("render: {} ({black} near-black of {drawn} face pixels)", path.display());
    assert!(drawn > 50_000, "too little drawn: {drawn}");
    assert!((black as f64) < 0.002 * drawn as f64, "{black} near-black pixels of {drawn}");
    // Padding: no transparent texel next to a layout texel.
    let (w, h) = (s.image.width() as usize, s.image.height() as usize);
    let layout = |x: usize, y: usize| !matches!(s.states[y * w + x], TexelState::Empty | TexelState::Padding);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            if s.states[y * w + x] == TexelState::Empty {
                assert!(!(layout(x - 1, y) || layout(x + 1, y) || layout(x, y - 1) || layout(x, y + 1)), "unpadded texel at ({x}, {y})");
            }
        }
    }
}

/// Diagnostics (run with `--ignored --nocapture`): texture error and correspondence error of the
/// automatic fit, the fit with the true target landmarks given, and the seed (landmark TPS).
#[test]
#[ignore = "diagnostic printout, no assertion"]
fn texture_error_by_placement() {
    let (src, src_lm) = source();
    let only = std::env::var("FR_DIAG_CASES").unwrap_or_default();
    for Case { name, dir, .. } in cases() {
        if !name.contains(only.as_str()) {
            continue;
        }
        let gt = io::read_mesh_default(dir.join("gt_registered.obj")).unwrap();
        let d = io::read_mesh_default(dir.join("target.obj")).unwrap().bounds().diagonal();
        let lm = dir.join("target_landmarks.json");
        let none: Vec<std::path::PathBuf> = Vec::new();
        let basis = fr_tests::ict_basis();
        for (label, tgt_lm, b, mode) in
            [("auto", None, &none, Mode::Refined), ("auto basis", None, &basis, Mode::Refined), ("lm+basis", Some(lm.as_path()), &basis, Mode::Refined)]
                .into_iter()
                .filter(|x| std::env::var("FR_DIAG_ONLY").map_or(true, |o| x.0 == o))
        {
            let r = fr_tests::register_with_basis(&src, &src_lm, &dir.join("target.obj"), tgt_lm, b, mode);
            let m = measure(&dir, &r.fitted);
            let mut e: Vec<f64> = gt.positions.iter().zip(&r.fitted.positions).map(|(a, b)| a.distance(*b) / d).collect();
            e.sort_by(f64::total_cmp);
            eprintln!(
                "    alignment: {:?} score {:.4} runner-up {:.4}, scale {:.4}",
                r.report.alignment.method, r.report.alignment.score, r.report.alignment.runner_up_score, r.report.alignment.target_from_source.scale
            );
            if let Some(f) = &r.report.basis_fit {
                let source = io::read_mesh_default(&src).unwrap();
                let mut bb = fr_core::basis::ShapeBasis::default();
                for p in b {
                    bb.extend(io::read_shape_basis(p, source.positions.len(), &io::Limits::default()).unwrap());
                }
                let shape = bb.apply(&source.positions, &f.coefficients);
                let mut e: Vec<f64> = gt.positions.iter().zip(&shape).map(|(a, p)| a.distance(f.target_from_source.apply(*p)) / d).collect();
                e.sort_by(f64::total_cmp);
                eprintln!(
                    "    basis fit: {} its {:?}, rmse {:.4} -> {:.4}, accepted {}/{}, basis-only corr median {:.3} p90 {:.3} % D",
                    f.iterations,
                    f.stop,
                    f.rmse_abs[0],
                    f.rmse_abs[1],
                    f.accepted,
                    f.samples,
                    100.0 * e[e.len() / 2],
                    100.0 * e[e.len() * 9 / 10]
                );
            }
            eprintln!(
                "{name:32} {label:10} mean {:.2} cov {:.1} % corr median {:.3} p90 {:.3} % D",
                m.mean_covered,
                100.0 * m.coverage,
                100.0 * e[e.len() / 2],
                100.0 * e[e.len() * 9 / 10]
            );
        }
    }
}
