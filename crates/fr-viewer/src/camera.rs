//! Orbit camera: yaw/pitch around a focus point, distance, pan; frame-all, front and side views;
//! pixel → world ray for picking.
//!
//! World coordinates are f64 (meshes may sit far from the origin); the GPU gets positions
//! relative to [`Camera::origin`] in f32.

use glam::{DVec3, Mat4, Vec3};

/// An orbit camera. Front view looks along −Z (from +Z), up is +Y.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// World point subtracted from every position before it goes to the GPU.
    pub origin: DVec3,
    /// Point orbited, relative to `origin`.
    pub focus: Vec3,
    /// Rotation about +Y, radians (0: front).
    pub yaw: f32,
    /// Rotation about the camera's right axis, radians (positive: looking down).
    pub pitch: f32,
    /// Distance from the focus.
    pub distance: f32,
    /// Vertical field of view, radians.
    pub fovy: f32,
    /// Radius of the framed scene (sets the clip planes).
    pub radius: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera { origin: DVec3::ZERO, focus: Vec3::ZERO, yaw: 0.0, pitch: 0.0, distance: 3.0, fovy: 35f32.to_radians(), radius: 1.0 }
    }
}

impl Camera {
    /// Frames a world box, keeping the view direction; `origin` becomes its centre.
    pub fn frame(&mut self, bounds: &fr_core::Aabb) {
        let r = (0.5 * bounds.diagonal()) as f32;
        if !(r > 0.0 && r.is_finite()) {
            return;
        }
        self.origin = bounds.center();
        self.focus = Vec3::ZERO;
        self.radius = r;
        self.distance = r / (0.5 * self.fovy).sin() * 1.05;
    }

    /// Front view (from +Z).
    pub fn front(&mut self) {
        self.yaw = 0.0;
        self.pitch = 0.0;
    }

    /// Side view (from +X, the subject's left).
    pub fn side(&mut self) {
        self.yaw = std::f32::consts::FRAC_PI_2;
        self.pitch = 0.0;
    }

    /// Unit vector from the focus to the eye.
    pub fn back(&self) -> Vec3 {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        Vec3::new(sy * cp, sp, cy * cp)
    }

    /// Eye position relative to `origin`.
    pub fn eye(&self) -> Vec3 {
        self.focus + self.back() * self.distance
    }

    /// Camera right and up axes.
    pub fn axes(&self) -> (Vec3, Vec3) {
        let b = self.back();
        let right = Vec3::Y.cross(b).try_normalize().unwrap_or(Vec3::X);
        (right, b.cross(right))
    }

    /// View matrix (relative to `origin`).
    pub fn view(&self) -> Mat4 {
        let (_, up) = self.axes();
        glam::camera::rh::view::look_at_mat4(self.eye(), self.focus, up)
    }

    /// Projection matrix (wgpu depth 0..1).
    pub fn proj(&self, aspect: f32) -> Mat4 {
        let near = (self.distance - 2.0 * self.radius).max(self.distance * 1e-3).max(1e-6);
        let far = self.distance + 2.0 * self.radius;
        glam::camera::rh::proj::directx::perspective(self.fovy, aspect.max(1e-3), near, far)
    }

    /// Projection × view.
    pub fn view_proj(&self, aspect: f32) -> Mat4 {
        self.proj(aspect) * self.view()
    }

    /// Orbit by a mouse drag of `(dx, dy)` pixels.
    pub fn orbit(&mut self, dx: f32, dy: f32) {
        self.yaw -= dx * 0.01;
        self.pitch = (self.pitch + dy * 0.01).clamp(-1.55, 1.55);
    }

    /// Pan by a mouse drag of `(dx, dy)` pixels in a view `height` pixels tall.
    pub fn pan(&mut self, dx: f32, dy: f32, height: f32) {
        let (right, up) = self.axes();
        let per_px = 2.0 * self.distance * (0.5 * self.fovy).tan() / height.max(1.0);
        self.focus += (-right * dx + up * dy) * per_px;
    }

    /// Zoom by `steps` (positive: closer).
    pub fn zoom(&mut self, steps: f32) {
        self.distance = (self.distance * (-steps * 0.1).exp()).clamp(self.radius * 0.05, self.radius * 50.0);
    }

    /// World-space ray (origin, unit direction) through pixel `(x, y)` of a `w × h` view.
    pub fn ray(&self, x: f32, y: f32, w: f32, h: f32) -> (DVec3, DVec3) {
        let inv = self.view_proj(w / h.max(1.0)).inverse();
        let ndc_x = 2.0 * x / w.max(1.0) - 1.0;
        let ndc_y = 1.0 - 2.0 * y / h.max(1.0);
        let p0 = inv.project_point3(Vec3::new(ndc_x, ndc_y, 0.0));
        let p1 = inv.project_point3(Vec3::new(ndc_x, ndc_y, 1.0));
        let dir = (p1 - p0).normalize_or_zero();
        (self.origin + p0.as_dvec3(), dir.as_dvec3())
    }

    /// Pixel position of a world point in a `w × h` view, with its depth (NDC z), or `None`
    /// behind the camera.
    pub fn project(&self, p: DVec3, w: f32, h: f32) -> Option<(f32, f32, f32)> {
        let local = (p - self.origin).as_vec3();
        let c = self.view_proj(w / h.max(1.0)) * local.extend(1.0);
        if c.w <= 0.0 {
            return None;
        }
        let n = c.truncate() / c.w;
        Some(((n.x + 1.0) * 0.5 * w, (1.0 - n.y) * 0.5 * h, n.z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_through_a_projected_point_passes_through_it() {
        let mut c = Camera::default();
        c.frame(&fr_core::Aabb { min: DVec3::new(10.0, 10.0, 10.0), max: DVec3::new(12.0, 11.0, 13.0) });
        c.orbit(40.0, -25.0);
        let p = DVec3::new(11.2, 10.3, 12.1);
        let (x, y, _) = c.project(p, 320.0, 240.0).unwrap();
        let (o, d) = c.ray(x, y, 320.0, 240.0);
        let dist = (p - o).cross(d).length();
        assert!(dist < 1e-4, "{dist}");
    }

    #[test]
    fn front_and_side_views_look_along_the_axes() {
        let mut c = Camera::default();
        c.front();
        assert!((c.back() - Vec3::Z).length() < 1e-6);
        c.side();
        assert!((c.back() - Vec3::X).length() < 1e-6);
    }
}
