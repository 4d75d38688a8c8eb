//! fr-viewer: a window onto an `fr register` output folder.
//!
//! - [`scene`]: the loaded registration and the view/edit state (no window, no GPU);
//! - [`camera`]: orbit camera, frame-all / front / side, picking rays;
//! - [`render`]: offscreen wgpu renderer (usable headless);
//! - [`heatmap`]: distance of the fitted mesh to the scan and its colour map;
//! - [`quality`]: the registration's per-vertex provenance and confidence (`quality.json`);
//! - [`animation`]: playback of a retargeted animation GLB;
//! - [`new_registration`]: a new registration from loose source / target / landmark files;
//! - [`worker`]: long work (a registration, a refinement re-run) in a worker thread;
//! - [`app`]: the eframe app (side panel + 3-D view).
//!
//! Loading errors are shown in the window, never panics.

pub mod animation;
pub mod app;
pub mod camera;
pub mod heatmap;
pub mod new_registration;
pub mod quality;
pub mod render;
pub mod scene;
pub mod worker;

pub use app::ViewerApp;
pub use scene::Scene;

/// When the process started (first call wins: `main` calls it first thing).
pub fn process_start() -> std::time::Instant {
    static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    *START.get_or_init(std::time::Instant::now)
}
