//! fr-viewer: a window onto an `fr register` output folder.
//!
//! - [`scene`]: the loaded registration and the view/edit state (no window, no GPU);
//! - [`camera`]: orbit camera, frame-all / front / side, picking rays;
//! - [`render`]: offscreen wgpu renderer (usable headless);
//! - [`app`]: the eframe app (side panel + 3-D view).
//!
//! Loading errors are shown in the window, never panics.

pub mod app;
pub mod camera;
pub mod render;
pub mod scene;

pub use app::ViewerApp;
pub use scene::Scene;
