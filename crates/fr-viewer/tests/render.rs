//! Offscreen render of the small registration, compared with a committed reference PNG.
//!
//! Runs on any wgpu adapter (CI: Mesa's lavapipe). Without an adapter the test is skipped with a
//! message, unless `FR_REQUIRE_GPU_TESTS` is set (then it fails). `FR_UPDATE_REFERENCE=1`
//! rewrites the reference.
//!
//! Tolerance: a pixel differs when a channel differs by more than 8/255; at most 0.5 % of the
//! pixels (384 of 76 800) may differ, and the mean absolute channel difference must stay below
//! 1/255. Why: rasterisers (lavapipe Vulkan, llvmpipe GL, real GPUs) agree inside triangles but
//! may flip pixels on silhouettes, the translucent layer's intersection curve and marker edges,
//! and float precision moves shading by a level or two. Measured here: Vulkan vs GL on llvmpipe,
//! 0–1 of 76 800 pixels (mean 0.0002/255). The reference has no wireframe: line rasterisation
//! differs between backends (~1 900 pixels Vulkan vs GL); the overlay is checked by
//! `toggles_and_views_change_the_image` instead. A real regression is far above the bound: hiding
//! the fitted layer alone changes more than 384 pixels (asserted below).

mod common;

use std::path::Path;

use fr_viewer::Scene;
use fr_viewer::camera::Camera;
use fr_viewer::render::{Gpu, SceneRenderer};
use fr_viewer::scene::{Layer, Shading};

const W: u32 = 320;
const H: u32 = 240;

fn gpu_or_skip() -> Option<Gpu> {
    match Gpu::headless() {
        Ok(g) => {
            eprintln!("rendering on {} ({:?}, {:?})", g.info.name, g.info.backend, g.info.device_type);
            Some(g)
        }
        Err(e) if std::env::var_os("FR_REQUIRE_GPU_TESTS").is_none() => {
            eprintln!("SKIPPED: {e}; install mesa-vulkan-drivers (lavapipe) or set FR_REQUIRE_GPU_TESTS=1 to make this a failure");
            None
        }
        Err(e) => panic!("FR_REQUIRE_GPU_TESTS is set but there is no adapter: {e}"),
    }
}

/// (differing pixels, mean absolute channel difference).
fn compare(a: &image::RgbaImage, b: &image::RgbaImage) -> (usize, f64) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut n = 0;
    let mut sum = 0u64;
    for (p, q) in a.pixels().zip(b.pixels()) {
        let d = (0..4).map(|c| (p[c] as i32 - q[c] as i32).unsigned_abs()).max().unwrap_or(0);
        sum += (0..3).map(|c| (p[c] as i32 - q[c] as i32).unsigned_abs() as u64).sum::<u64>();
        if d > 8 {
            n += 1;
        }
    }
    (n, sum as f64 / (3.0 * a.width() as f64 * a.height() as f64))
}

fn check_against(img: &image::RgbaImage, name: &str) {
    let reference = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference").join(name);
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fr-viewer-{name}"));
    img.save(&out).unwrap();
    if std::env::var_os("FR_UPDATE_REFERENCE").is_some() {
        std::fs::create_dir_all(reference.parent().unwrap()).unwrap();
        img.save(&reference).unwrap();
        eprintln!("updated {}", reference.display());
        return;
    }
    let want = image::open(&reference).unwrap_or_else(|e| panic!("cannot read {}: {e} (FR_UPDATE_REFERENCE=1 writes it)", reference.display())).to_rgba8();
    let (n, mean) = compare(img, &want);
    eprintln!("{name}: {n} of {} pixels differ by more than 8/255, mean abs difference {mean:.4}/255 (rendered: {})", W * H, out.display());
    assert!(n <= (W * H / 200) as usize && mean < 1.0, "{name}: {n} pixels differ (mean {mean:.3}); rendered image in {}", out.display());
}

fn small_scene(name: &str) -> Scene {
    let d = common::fresh_dir(name);
    common::write_small_registration(&d);
    Scene::load(&d).unwrap()
}

#[test]
fn renders_the_small_registration_like_the_reference() {
    let Some(gpu) = gpu_or_skip() else { return };
    let mut scene = small_scene("render-ref");
    scene.view.layer_mut(Layer::Target).opacity = 0.45;
    // No wireframe in the reference: line rasterisation differs between backends (GL vs Vulkan
    // on llvmpipe: ~1 900 of 76 800 pixels); the toggles test checks the overlay is drawn.
    scene.selected = Some(0);
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    cam.orbit(-45.0, 35.0);
    let mut r = SceneRenderer::new(&gpu.device);
    let img = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    check_against(&img, "small_registration.png");
}

#[test]
fn toggles_and_views_change_the_image() {
    let Some(gpu) = gpu_or_skip() else { return };
    let mut scene = small_scene("render-toggles");
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    let mut r = SceneRenderer::new(&gpu.device);
    let base = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    // Something is drawn: not just background.
    let bg = base.get_pixel(0, 0).0;
    let covered = base.pixels().filter(|p| p.0 != bg).count();
    assert!(covered > (W * H / 10) as usize, "only {covered} pixels drawn");
    // Hiding every layer and the markers leaves the background.
    for l in Layer::ALL {
        scene.view.layer_mut(l).visible = false;
    }
    scene.view.landmarks = false;
    let empty = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(empty.pixels().all(|p| p.0 == bg));
    scene.view = Default::default();
    // The wireframe overlay draws lines over the meshes.
    scene.view.wireframe = true;
    let wire = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&base, &wire).0 > 1000, "the wireframe overlay changes the image");
    scene.view.wireframe = false;
    // Translucency: a half-transparent scan shows the fitted mesh through it.
    scene.view.layer_mut(Layer::Target).opacity = 0.5;
    let half = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&base, &half).0 > 1000, "opacity changes the image");
    scene.view.layer_mut(Layer::Target).opacity = 1.0;
    // The side view differs from the front view.
    cam.side();
    let side = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&base, &side).0 > 1000);
    cam.front();
    let again = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert_eq!(compare(&base, &again).0, 0, "rendering is repeatable");
    // Dragging a landmark re-warps the fitted mesh on the GPU (vertex buffer rewritten in place)
    // and moves its marker.
    let lm = scene.target_landmarks[0].point();
    let (x, y, _) = cam.project(lm, W as f32, H as f32).unwrap();
    let (o, d) = cam.ray(x + 25.0, y - 10.0, W as f32, H as f32);
    let hit = scene.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY).expect("the ray hits the scan");
    scene.begin_edit();
    scene.move_landmark(0, &hit).unwrap();
    let moved = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&again, &moved).0 > 50, "the edit shows");
    assert!(scene.undo());
    let undone = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert_eq!(compare(&base, &undone).0, 0, "undo restores the image");
    // The comparison catches a missing layer (the tolerance is far below a real regression).
    scene.view.layer_mut(Layer::Fitted).visible = false;
    let no_fit = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&base, &no_fit).0 > (W * H / 200) as usize);
}

/// Fraction of pixels whose colour is within 40/255 (per channel, before shading) of a hue:
/// pixels where `rgb` is a positive multiple of `c` within the tolerance.
fn share_like(img: &image::RgbaImage, c: [u8; 3]) -> f64 {
    let c = [c[0] as f64, c[1] as f64, c[2] as f64];
    let n = img
        .pixels()
        .filter(|p| {
            let q = [p[0] as f64, p[1] as f64, p[2] as f64];
            let s = (q[0] * c[0] + q[1] * c[1] + q[2] * c[2]) / (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
            s > 0.3 && (0..3).all(|k| (q[k] - s * c[k]).abs() < 40.0)
        })
        .count();
    n as f64 / (img.width() * img.height()) as f64
}

#[test]
fn renders_the_textured_registration_like_the_reference() {
    let Some(gpu) = gpu_or_skip() else { return };
    let d = common::fresh_dir("render-textured");
    common::write_small_textured_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    assert!(scene.warnings.is_empty(), "{:?}", scene.warnings);
    assert!(scene.textures[Layer::Target.index()].is_some() && scene.textures[Layer::Fitted.index()].is_some());
    assert_eq!(scene.view.shading, Shading::Textured, "a textured registration opens textured");
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    cam.orbit(-45.0, 35.0);
    let mut r = SceneRenderer::new(&gpu.device);
    let textured = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    check_against(&textured, "small_registration_textured.png");
    // The synthesized texture's blue squares show on the fitted mesh (drawn in front); hiding
    // the fitted layer shows the scan's red squares instead.
    let blue = share_like(&textured, [30, 90, 220]);
    assert!(blue > 0.03, "blue texels of the fitted texture: {blue:.3} of the image");
    scene.view.layer_mut(Layer::Fitted).visible = false;
    let scan = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    let (red, blue_scan) = (share_like(&scan, [230, 60, 40]), share_like(&scan, [30, 90, 220]));
    assert!(red > 0.03 && blue_scan < 0.2 * blue, "scan texture: red {red:.3}, blue {blue_scan:.3}");
    scene.view.layer_mut(Layer::Fitted).visible = true;
    // Smooth shading has none of the texture's colours.
    scene.view.shading = Shading::Smooth;
    let smooth = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(share_like(&smooth, [30, 90, 220]) < 0.2 * blue);
    assert!(compare(&smooth, &textured).0 > (W * H / 20) as usize);
}

#[test]
fn the_heatmap_colours_the_fitted_mesh_by_its_distance_to_the_scan() {
    let Some(gpu) = gpu_or_skip() else { return };
    let mut scene = small_scene("render-heat");
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    let mut r = SceneRenderer::new(&gpu.device);
    let smooth = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    scene.view.shading = Shading::Heatmap;
    scene.wait_background();
    let h = scene.heatmap.clone().expect("computed");
    assert_eq!(h.geometry_version, scene.geometry_version);
    let range = scene.heat_range_abs().expect("the range is set from the first heatmap");
    assert!(range >= h.p95_abs && range <= 2.5 * h.p95_abs, "range {range} vs p95 {}", h.p95_abs);
    let heat = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    check_against(&heat, "small_registration_heatmap.png");
    assert!(compare(&smooth, &heat).0 > (W * H / 20) as usize, "the heatmap changes the fitted mesh's colours");
    // A smaller range turns more of the mesh red.
    let red_before = share_like(&heat, [237, 48, 39]);
    scene.view.heat_range_rel = Some(scene.view.heat_range_rel.unwrap() / 4.0);
    let hotter = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(share_like(&hotter, [237, 48, 39]) > red_before + 0.01, "red share {red_before:.3} → {:.3}", share_like(&hotter, [237, 48, 39]));
}

/// Of the pixels the fitted layer covers when drawn alone (`mask`: not background), the share
/// whose colour is the scan's grey (red ≈ blue) rather than the fitted layer's orange.
fn scan_showing_through(img: &image::RgbaImage, alone: &image::RgbaImage) -> f64 {
    let bg = alone.get_pixel(0, 0).0;
    let (mut covered, mut grey) = (0usize, 0usize);
    for (p, a) in img.pixels().zip(alone.pixels()) {
        if a.0 != bg {
            covered += 1;
            if (p[0] as i32 - p[2] as i32).abs() < 24 {
                grey += 1;
            }
        }
    }
    grey as f64 / covered.max(1) as f64
}

#[test]
fn layers_that_lie_on_each_other_render_cleanly() {
    let Some(gpu) = gpu_or_skip() else { return };
    let d = common::fresh_dir("render-coincident");
    common::write_coincident_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    assert!(scene.warnings.is_empty(), "{:?}", scene.warnings);
    // The measured gap is of the scan's noise (its vertices poke out up to the amplitude, evenly
    // spread): 2.5 medians of it.
    let gap = scene.layer_gap_abs;
    assert!(gap > 0.8 * common::COINCIDENT_NOISE && gap <= 1.5 * common::COINCIDENT_NOISE, "gap {gap}");
    scene.view.landmarks = false;
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    cam.orbit(-30.0, 20.0);
    let mut r = SceneRenderer::new(&gpu.device);
    let both = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    check_against(&both, "coincident_layers.png");
    scene.view.layer_mut(Layer::Target).visible = false;
    let alone = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    scene.view.layer_mut(Layer::Target).visible = true;
    let through = scan_showing_through(&both, &alone);
    assert!(through < 0.005, "the scan speckles through the fitted layer on {:.2} % of it", 100.0 * through);
    // Without the measured gap (the fixed 0.1 % pull alone) the noisy scan does speckle through:
    // the check above can fail.
    scene.layer_gap_abs = 0.0;
    let speckled = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    let without = scan_showing_through(&speckled, &alone);
    assert!(without > 0.05, "without the gap pull only {:.2} % shows through", 100.0 * without);
}

#[test]
fn the_confidence_and_provenance_shadings_colour_the_fitted_mesh() {
    let Some(gpu) = gpu_or_skip() else { return };
    let d = common::fresh_dir("render-confidence");
    common::write_coincident_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    let q = scene.quality.clone().expect("quality.json is loaded");
    let [fitted, filled, _] = q.counts();
    assert!(fitted > 0 && filled > 0, "{:?}", q.counts());
    scene.view.landmarks = false;
    scene.view.layer_mut(Layer::Target).visible = false;
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    let mut r = SceneRenderer::new(&gpu.device);
    let smooth = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    scene.view.shading = Shading::Confidence;
    let conf = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    check_against(&conf, "coincident_confidence.png");
    assert!(compare(&smooth, &conf).0 > (W * H / 20) as usize, "the confidence changes the colours");
    // Confident (green) and unconfident (red to orange: the hole and the crop) parts both show.
    let share = |img: &image::RgbaImage, f: &dyn Fn(i32, i32, i32) -> bool| {
        img.pixels().filter(|p| f(p[0] as i32, p[1] as i32, p[2] as i32)).count() as f64 / (W * H) as f64
    };
    let green = share(&conf, &|r, g, b| g > r + 40 && b < 60);
    let red = share(&conf, &|r, g, b| r > g + 40 && b < 60);
    assert!(green > 0.05 && red > 0.005, "green {green:.3}, red {red:.3}");
    scene.view.shading = Shading::Provenance;
    let prov = r.render_to_image(&gpu, &scene, &cam, W, H).unwrap();
    assert!(compare(&conf, &prov).0 > (W * H / 20) as usize, "provenance is another colouring");
    let blue = share(&prov, &|r, g, b| b > g + 30 && g > r + 30);
    let orange = share(&prov, &|r, g, b| r > g + 20 && g > b + 60);
    assert!(blue > 0.05 && orange > 0.005, "fitted blue {blue:.3}, filled orange {orange:.3}");
    // The hovered vertex: a ray through a fitted vertex finds it.
    // (A filled vertex inside the hole, not on the mesh's outer edge, where a ray may graze past.)
    let hole = glam::DVec2::new(-0.35 * 1.2, 0.3 * 1.2);
    let v = (0..q.provenance.len())
        .filter(|&i| q.provenance[i] == fr_core::quality::Provenance::Filled)
        .min_by(|&i, &j| scene.fitted.positions[i].truncate().distance(hole).total_cmp(&scene.fitted.positions[j].truncate().distance(hole)))
        .unwrap();
    let p = scene.fitted.positions[v];
    let (x, y, _) = cam.project(p, W as f32, H as f32).expect("on screen");
    let (o, dir) = cam.ray(x, y, W as f32, H as f32);
    let hovered = scene.fitted_vertex_at(o, dir).expect("the ray hits the fitted mesh");
    assert!(scene.fitted.positions[hovered].distance(p) < 0.08, "hovered {hovered} for {v}");
}
