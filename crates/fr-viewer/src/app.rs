//! The eframe app: a side panel (open, layers, view, edits, report figures) and the 3-D view in
//! the central panel, drawn by [`SceneRenderer`] into its own texture and shown as an image.

use std::path::{Path, PathBuf};

use eframe::egui;
use eframe::egui_wgpu;
use egui::{Color32, Key, KeyboardShortcut, Modifiers, PointerButton, Rect, Sense, pos2};

use crate::camera::Camera;
use crate::new_registration::{NewRegistration, RegisterJob};
use crate::render::SceneRenderer;
use crate::scene::{Layer, RefineOutcome, Scene, Shading};

/// GPU pieces the app uses when eframe runs on wgpu.
struct Gfx {
    render_state: egui_wgpu::RenderState,
    renderer: SceneRenderer,
    texture: Option<(egui::TextureId, (u32, u32))>,
}

/// The viewer window's state.
pub struct ViewerApp {
    /// The open registration, if any.
    pub scene: Option<Scene>,
    /// The last error (loading, saving, editing), shown in the window.
    pub error: Option<String>,
    /// Last informational message (saved, …).
    pub status: Option<String>,
    /// The camera.
    pub camera: Camera,
    /// Folder typed in the "Open" field.
    pub open_text: String,
    /// Where "Save landmarks" writes.
    pub save_text: String,
    /// Landmark being dragged.
    pub dragging: Option<usize>,
    /// Where the 3-D view was last laid out (points).
    pub view_rect: Option<Rect>,
    printed_layout: Option<String>,
    gfx: Option<Gfx>,
    /// An edit finished this frame: autosave and re-run the refinement at the end of the frame.
    edit_finished_pending: bool,
    /// Animation playing (else paused / rest pose).
    pub playing: bool,
    /// The close-with-unsaved-changes prompt is open.
    pub confirm_close: bool,
    /// The user chose to close; the next close request goes through.
    close_confirmed: bool,
    /// Re-run the refinement after each finished edit (drag release, undo, redo, restore).
    pub auto_refine: bool,
    /// With `FR_VIEWER_TIME_TO_FIRST_FRAME` set: when the app was created (or the process
    /// start given in it), until the first frame showing the scene has been submitted.
    first_frame_clock: Option<std::time::Instant>,
    printed_first_frame: bool,
    /// The "New registration" panel (loose source / target / landmark files).
    pub new_reg: NewRegistration,
    /// A new registration running in a worker thread.
    pub register_job: Option<RegisterJob>,
    /// Files were assigned: unfold the "New registration" panel next frame.
    reveal_new_reg: bool,
    /// The in-window file picker, open for one field.
    pub picker: Option<(Pick, egui_file::FileDialog)>,
    /// The fitted vertex under the pointer (for the confidence / provenance read-out).
    pub hovered_vertex: Option<usize>,
}

/// Which field the file picker fills.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pick {
    /// The registration folder to open (opened when picked).
    OpenFolder,
    /// New registration: the source mesh.
    Source,
    /// New registration: the target scan.
    Target,
    /// New registration: the source landmarks.
    SourceLandmarks,
    /// New registration: the target landmarks.
    TargetLandmarks,
    /// New registration: the output folder.
    OutFolder,
}

impl Pick {
    fn folder(self) -> bool {
        matches!(self, Pick::OpenFolder | Pick::OutFolder)
    }

    /// The picker window's title.
    fn title(self) -> &'static str {
        match self {
            Pick::OpenFolder => "Open a registration folder",
            Pick::Source => "Source mesh",
            Pick::Target => "Target scan",
            Pick::SourceLandmarks => "Source landmarks",
            Pick::TargetLandmarks => "Target landmarks",
            Pick::OutFolder => "Output folder",
        }
    }
}

/// Pixels within which a click grabs a landmark marker.
const GRAB_RADIUS_PX: f32 = 10.0;

impl ViewerApp {
    /// The app, opening `dir` if given; the renderer comes from eframe's wgpu state (none: the
    /// panels still work and the view says why it is empty).
    pub fn new(cc: &eframe::CreationContext<'_>, dir: Option<PathBuf>) -> ViewerApp {
        let gfx = cc.wgpu_render_state.as_ref().map(|rs| Gfx { renderer: SceneRenderer::new(&rs.device), render_state: rs.clone(), texture: None });
        let mut app = ViewerApp {
            scene: None,
            error: None,
            status: None,
            camera: Camera::default(),
            open_text: String::new(),
            save_text: String::new(),
            dragging: None,
            view_rect: None,
            printed_layout: None,
            gfx,
            edit_finished_pending: false,
            playing: false,
            confirm_close: false,
            close_confirmed: false,
            auto_refine: true,
            printed_first_frame: false,
            new_reg: NewRegistration::default(),
            register_job: None,
            reveal_new_reg: false,
            picker: None,
            hovered_vertex: None,
            first_frame_clock: std::env::var_os("FR_VIEWER_TIME_TO_FIRST_FRAME").map(|_| crate::process_start()),
        };
        if let Some(d) = dir {
            app.open(&d);
        }
        app
    }

    /// Opens a registration folder; on failure the error is shown and the current scene kept.
    pub fn open(&mut self, dir: &Path) {
        self.open_text = dir.display().to_string();
        match Scene::load(dir) {
            Ok(s) => {
                self.camera = Camera::default();
                self.camera.frame(&s.visible_bounds());
                self.save_text = dir.join("landmarks_corrected.json").display().to_string();
                self.scene = Some(s);
                self.error = None;
                self.status = Some(format!("opened {}", dir.display()));
                self.dragging = None;
                self.playing = false;
            }
            Err(e) => {
                self.error = Some(e);
                self.status = None;
            }
        }
    }

    fn side_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("fr-viewer");
        ui.horizontal(|ui| {
            let l = ui.label("Folder:");
            ui.text_edit_singleline(&mut self.open_text).labelled_by(l.id);
            if ui.button("Browse…").on_hover_text("Pick a registration folder").clicked() {
                let start = PathBuf::from(self.open_text.trim());
                self.open_picker(Pick::OpenFolder, &start);
            }
        });
        if ui.button("Open").clicked() {
            let p = PathBuf::from(self.open_text.trim());
            self.open(&p);
        }
        if let Some(e) = &self.error {
            ui.colored_label(Color32::from_rgb(255, 90, 80), format!("Error: {e}"));
        }
        if let Some(s) = &self.status {
            ui.weak(s.as_str());
        }
        self.new_registration_panel(ui);
        let Some(scene) = self.scene.as_mut() else {
            ui.label("Open a registration: fr-viewer DIR (the --out folder of fr register), or start one from files above.");
            return;
        };
        for w in &scene.warnings {
            ui.colored_label(Color32::from_rgb(240, 190, 60), format!("Warning: {w}"));
        }
        ui.separator();
        ui.strong("Layers");
        for layer in Layer::ALL {
            let lv = scene.view.layer_mut(layer);
            ui.horizontal(|ui| {
                ui.checkbox(&mut lv.visible, layer.label());
                ui.add(egui::Slider::new(&mut lv.opacity, 0.0..=1.0).text("opacity"));
            });
        }
        ui.horizontal_wrapped(|ui| {
            ui.label("Shading:");
            for m in Shading::ALL {
                ui.radio_value(&mut scene.view.shading, m, m.label());
            }
        });
        if matches!(scene.view.shading, Shading::Confidence | Shading::Provenance) {
            match &scene.quality {
                None => {
                    ui.weak("No quality.json in this registration (made by an older fr register).");
                }
                Some(q) => {
                    let [f, fi, r] = q.counts();
                    let n = q.provenance.len().max(1) as f64;
                    ui.label(format!(
                        "Fitted {:.1} %, filled {:.1} %, rejected {:.1} %; mean confidence {:.2}",
                        100.0 * f as f64 / n,
                        100.0 * fi as f64 / n,
                        100.0 * r as f64 / n,
                        q.confidence.iter().sum::<f64>() / n
                    ));
                    ui.weak("Hover the fitted face for a vertex's values.");
                }
            }
        }
        if scene.view.shading == Shading::Textured && scene.textures.iter().all(Option::is_none) {
            ui.weak("No textures in this registration (run fr register --texture).");
        }
        if scene.view.shading == Shading::Heatmap {
            let d = scene.target_diagonal();
            let mut pct = 100.0 * scene.view.heat_range_rel.unwrap_or(0.01);
            let r = ui.add(egui::Slider::new(&mut pct, 0.01..=10.0).logarithmic(true).text("% of D = red"));
            if r.changed() {
                scene.view.heat_range_rel = Some(pct / 100.0);
            }
            match &scene.heatmap {
                Some(h) => {
                    ui.label(format!(
                        "Distance to the scan: median {:.3e} ({:.3} % of D), p95 {:.3e} ({:.3} % of D)",
                        h.median_abs,
                        100.0 * h.median_abs / d,
                        h.p95_abs,
                        100.0 * h.p95_abs / d
                    ));
                }
                None => {
                    ui.horizontal(|ui| {
                        ui.spinner();
                        ui.label("computing the heatmap…");
                    });
                }
            }
        }
        ui.checkbox(&mut scene.view.wireframe, "Wireframe overlay");
        ui.checkbox(&mut scene.view.landmarks, "Landmark markers");
        ui.horizontal(|ui| {
            if ui.button("Frame all").clicked() {
                self.camera.frame(&scene.visible_bounds());
            }
            if ui.button("Front").clicked() {
                self.camera.front();
            }
            if ui.button("Side").clicked() {
                self.camera.side();
            }
        });
        if let Some(a) = &scene.animation {
            ui.separator();
            ui.strong(format!("Animation ({} morph targets, {:.2} s)", a.targets(), a.duration()));
            ui.weak(a.path.display().to_string());
            let dur = a.duration();
            let mut t = scene.anim_time.unwrap_or(0.0);
            ui.horizontal(|ui| {
                if ui.button(if self.playing { "Pause" } else { "Play" }).clicked() {
                    self.playing = !self.playing;
                    if self.playing && t >= dur {
                        t = 0.0;
                    }
                    scene.set_anim_time(Some(t));
                }
                if ui.button("Rest pose").clicked() {
                    self.playing = false;
                    scene.set_anim_time(None);
                }
            });
            if ui.add(egui::Slider::new(&mut t, 0.0..=dur.max(1e-6)).text("s")).changed() {
                self.playing = false;
                scene.set_anim_time(Some(t));
            }
        }
        ui.separator();
        ui.strong("Landmark edits");
        if let Some(o) = &scene.offered {
            let what = if o.autosave { "Unsaved corrections from an earlier session" } else { "Saved corrections" };
            let autosave = o.autosave;
            ui.colored_label(Color32::from_rgb(240, 190, 60), format!("{what} found: {}", o.path.display()));
            ui.horizontal(|ui| {
                if ui.button("Restore").clicked() {
                    match scene.restore_offered() {
                        Ok(_) => self.edit_finished_pending = true,
                        Err(e) => self.error = Some(e),
                    }
                }
                if ui.button(if autosave { "Discard" } else { "Ignore" }).clicked() {
                    scene.discard_offered();
                }
            });
        }
        ui.horizontal(|ui| {
            if ui.add_enabled(scene.can_undo(), egui::Button::new("Undo")).clicked() && scene.undo() {
                self.edit_finished_pending = true;
            }
            if ui.add_enabled(scene.can_redo(), egui::Button::new("Redo")).clicked() && scene.redo() {
                self.edit_finished_pending = true;
            }
        });
        ui.checkbox(&mut self.auto_refine, "Re-run the refinement after each edit");
        match &scene.refine_job {
            Some(job) => {
                let stage = job.worker.stage();
                ui.horizontal(|ui| {
                    ui.spinner();
                    ui.label(format!("Refining: {stage} ({:.1} s)", job.worker.started.elapsed().as_secs_f64()));
                });
            }
            None => match &scene.refine_outcome {
                Some(RefineOutcome::Done { seconds, median_rel }) => {
                    ui.weak(format!("Refinement re-run done in {seconds:.2} s: surface error median {:.4} % of D", 100.0 * median_rel));
                }
                Some(RefineOutcome::Discarded) => {
                    ui.weak("A refinement re-run was dropped: the landmarks changed meanwhile");
                }
                Some(RefineOutcome::Failed(e)) => {
                    ui.colored_label(Color32::from_rgb(255, 90, 80), format!("Refinement re-run failed: {e}"));
                }
                None => {}
            },
        }
        ui.horizontal(|ui| {
            let l = ui.label("Save to:");
            ui.text_edit_singleline(&mut self.save_text).labelled_by(l.id);
        });
        let save_label = if scene.dirty { "Save landmarks + fitted mesh *" } else { "Save landmarks + fitted mesh" };
        if ui.button(save_label).on_hover_text("Ctrl+S").clicked() {
            self.save();
        }
        let Some(scene) = self.scene.as_mut() else { return };
        if let Some(i) = scene.selected
            && let Some(l) = scene.target_landmarks.get(i)
        {
            ui.label(format!("Selected: {} at [{:.4}, {:.4}, {:.4}]", l.name, l.position[0], l.position[1], l.position[2]));
        }
        ui.separator();
        if let Some(q) = &scene.quality {
            quality_summary(ui, &q.summary);
        }
        let f = &scene.figures;
        ui.strong("Report");
        ui.label(format!("Mode {}, alignment {}", f.mode, f.alignment));
        let [mean, median, p95, max] = f.surface_error;
        ui.label(format!("Surface error, % of D (target diagonal D = {:.4}):", f.target_diagonal));
        ui.label(format!("  mean {:.4}  median {:.4}  p95 {:.4}  max {:.4}", 100.0 * mean, 100.0 * median, 100.0 * p95, 100.0 * max));
        ui.label(format!("  over {} face-area vertices", f.face_area_vertices));
        egui::CollapsingHeader::new("Timings").default_open(false).show(ui, |ui| {
            for (stage, s) in &f.timings {
                ui.label(format!("{stage}: {s:.3} s"));
            }
            ui.label(format!("total: {:.3} s", f.total_seconds));
        });
        egui::CollapsingHeader::new(format!("Landmarks ({})", f.landmarks.len())).default_open(true).show(ui, |ui| {
            egui::ScrollArea::vertical().max_height(260.0).show(ui, |ui| {
                egui::Grid::new("landmark_table").striped(true).show(ui, |ui| {
                    ui.strong("name");
                    ui.strong("residual");
                    ui.strong("confidence");
                    ui.end_row();
                    for (i, l) in f.landmarks.iter().enumerate() {
                        let sel = scene.selected.is_some_and(|s| scene.target_landmarks.get(s).is_some_and(|t| t.name == l.name));
                        if ui.selectable_label(sel, format!("{}{}", l.name, if l.given { " (given)" } else { "" })).clicked() {
                            scene.selected = scene.target_landmarks.iter().position(|t| t.name == l.name).or(Some(i));
                        }
                        ui.label(format!("{:.4}", l.residual_abs));
                        ui.label(format!("{:.3}", l.confidence));
                        ui.end_row();
                    }
                });
            });
        });
    }

    /// Landmark marker nearest to the pixel `p` (view-relative), within the grab radius.
    fn landmark_at(&self, scene: &Scene, p: egui::Pos2, w: f32, h: f32) -> Option<usize> {
        let mut best: Option<(usize, f32)> = None;
        for (i, l) in scene.target_landmarks.iter().enumerate() {
            if let Some((x, y, _)) = self.camera.project(l.point(), w, h) {
                let d = (pos2(x, y) - p).length();
                if d <= GRAB_RADIUS_PX && best.is_none_or(|b| d < b.1) {
                    best = Some((i, d));
                }
            }
        }
        best.map(|b| b.0)
    }

    fn central(&mut self, ui: &mut egui::Ui) {
        let size = ui.available_size();
        let (rect, response) = ui.allocate_exact_size(size, Sense::click_and_drag());
        self.view_rect = Some(rect);
        let (w, h) = (rect.width().max(1.0), rect.height().max(1.0));
        let Some(scene) = self.scene.as_ref() else {
            ui.painter().text(rect.center(), egui::Align2::CENTER_CENTER, "No registration open", egui::FontId::proportional(18.0), Color32::GRAY);
            return;
        };
        // Input: landmark drag (primary, starting on a marker), orbit (primary), pan (secondary
        // or middle), zoom (scroll).
        let press = ui.input(|i| i.pointer.press_origin()).map(|p| p - rect.min.to_vec2());
        if response.drag_started_by(PointerButton::Primary) {
            self.dragging = if scene.view.landmarks { press.and_then(|p| self.landmark_at(scene, p, w, h)) } else { None };
            if let (Some(i), Some(s)) = (self.dragging, self.scene.as_mut()) {
                s.selected = Some(i);
                s.begin_edit();
            }
        }
        if response.dragged_by(PointerButton::Primary) {
            match self.dragging {
                Some(i) => {
                    if let (Some(p), Some(s)) = (response.interact_pointer_pos(), self.scene.as_mut()) {
                        let local = p - rect.min;
                        let (o, d) = self.camera.ray(local.x, local.y, w, h);
                        if let Some(hit) = s.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY)
                            && let Err(e) = s.move_landmark(i, &hit)
                        {
                            self.error = Some(e);
                        }
                    }
                }
                None => {
                    let d = response.drag_delta();
                    self.camera.orbit(d.x, d.y);
                }
            }
        }
        if response.drag_stopped() && self.dragging.take().is_some() {
            self.edit_finished_pending = true;
        }
        if response.dragged_by(PointerButton::Secondary) || response.dragged_by(PointerButton::Middle) {
            let d = response.drag_delta();
            self.camera.pan(d.x, d.y, h);
        }
        if response.clicked()
            && let (Some(p), Some(s)) = (response.interact_pointer_pos(), self.scene.as_ref())
        {
            let sel = self.landmark_at(s, p - rect.min.to_vec2(), w, h);
            if let Some(s) = self.scene.as_mut() {
                s.selected = sel;
            }
        }
        if response.hovered() {
            let scroll = ui.input(|i| i.smooth_scroll_delta.y);
            if scroll != 0.0 {
                self.camera.zoom(scroll / 40.0);
            }
        }
        self.print_layout(rect, ui.ctx().pixels_per_point());
        self.quality_hover(&response, rect);
        let Some(scene) = self.scene.as_ref() else { return };
        let Some(gfx) = self.gfx.as_mut() else {
            ui.painter().text(
                rect.center(),
                egui::Align2::CENTER_CENTER,
                "No GPU renderer (eframe is not running on wgpu)",
                egui::FontId::proportional(16.0),
                Color32::GRAY,
            );
            return;
        };
        let ppp = ui.ctx().pixels_per_point();
        let (pw, ph) = ((w * ppp).round().max(1.0) as u32, (h * ppp).round().max(1.0) as u32);
        let rs = &gfx.render_state;
        gfx.renderer.render(&rs.device, &rs.queue, scene, &self.camera, pw, ph);
        if let Some(view) = gfx.renderer.color_view() {
            let size = gfx.renderer.size();
            let mut egui_renderer = rs.renderer.write();
            let id = match gfx.texture {
                Some((id, s)) if s == size => id,
                Some((id, _)) => {
                    egui_renderer.update_egui_texture_from_wgpu_texture(&rs.device, view, wgpu::FilterMode::Linear, id);
                    id
                }
                None => egui_renderer.register_native_texture(&rs.device, view, wgpu::FilterMode::Linear),
            };
            gfx.texture = Some((id, size));
            ui.painter().image(id, rect, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
        }
        self.legend(ui, rect);
        let Some(gfx) = self.gfx.as_ref() else { return };
        if !gfx.renderer.too_large.is_empty() {
            let names: Vec<&str> = gfx.renderer.too_large.iter().map(|l| l.label()).collect();
            ui.painter().text(
                rect.left_top() + egui::vec2(8.0, 8.0),
                egui::Align2::LEFT_TOP,
                format!("Too large for the GPU's buffers, not drawn: {}", names.join(", ")),
                egui::FontId::proportional(14.0),
                Color32::from_rgb(255, 90, 80),
            );
        }
        // The hovered vertex's confidence and provenance.
        if let (Some(v), Some(q), Some(p)) = (self.hovered_vertex, scene.quality.as_ref(), response.hover_pos())
            && let (Some(prov), Some(conf)) = (q.provenance.get(v), q.confidence.get(v))
        {
            let text = format!("vertex {v}: {}, confidence {conf:.2}", prov.name());
            ui.painter().text(p + egui::vec2(14.0, 14.0), egui::Align2::LEFT_TOP, text, egui::FontId::proportional(14.0), Color32::WHITE);
        }
        // Landmark name on hover.
        if scene.view.landmarks
            && let Some(p) = response.hover_pos()
            && let Some(i) = self.landmark_at(scene, p - rect.min.to_vec2(), w, h)
            && let Some(l) = scene.target_landmarks.get(i)
        {
            ui.painter().text(p + egui::vec2(12.0, -12.0), egui::Align2::LEFT_BOTTOM, &l.name, egui::FontId::proportional(14.0), Color32::YELLOW);
        }
    }

    /// Saves the landmarks to the "Save to" path and the re-warped fitted mesh beside it.
    pub fn save(&mut self) {
        let Some(scene) = self.scene.as_mut() else { return };
        let p = PathBuf::from(self.save_text.trim());
        match scene.save_edits(&p) {
            Ok(mesh) => {
                self.status = Some(format!("saved {} and {}", p.display(), mesh.display()));
                self.error = None;
            }
            Err(e) => self.error = Some(e),
        }
    }

    /// With `FR_VIEWER_PRINT_LAYOUT` set, prints the view rectangle and the landmarks' window
    /// positions (points) as one JSON line whenever they change: scripts driving the real window
    /// (xdotool under Xvfb) read it to know where to press.
    fn print_layout(&mut self, rect: Rect, ppp: f32) {
        if std::env::var_os("FR_VIEWER_PRINT_LAYOUT").is_none() {
            return;
        }
        let Some(scene) = self.scene.as_ref() else { return };
        let (w, h) = (rect.width(), rect.height());
        let lms: Vec<[f32; 2]> = scene
            .target_landmarks
            .iter()
            .map(|l| self.camera.project(l.point(), w, h).map_or([f32::NAN; 2], |(x, y, _)| [rect.min.x + x, rect.min.y + y]))
            .collect();
        let line = serde_json::json!({"view_rect": [rect.min.x, rect.min.y, rect.max.x, rect.max.y], "pixels_per_point": ppp, "landmarks": lms}).to_string();
        if self.printed_layout.as_deref() != Some(line.as_str()) {
            println!("{line}");
            self.printed_layout = Some(line);
        }
    }

    fn shortcuts(&mut self, ui: &mut egui::Ui) {
        if ui.input_mut(|i| i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::S))) {
            self.save();
        }
        let redo = ui.input_mut(|i| i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND | Modifiers::SHIFT, Key::Z)));
        let undo = ui.input_mut(|i| i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::Z)));
        if let Some(s) = self.scene.as_mut()
            && ((redo && s.redo()) || (!redo && undo && s.undo()))
        {
            self.edit_finished_pending = true;
        }
    }
}

impl ViewerApp {
    /// After a finished edit (drag release, undo, redo, restore): autosave, re-run the refinement.
    fn edit_finished(&mut self) {
        let Some(s) = self.scene.as_mut() else { return };
        if let Err(e) = s.autosave() {
            self.error = Some(e);
        }
        if self.auto_refine
            && let Err(e) = s.start_refinement()
        {
            self.status = Some(format!("refinement not re-run: {e}"));
        }
    }

    /// Opens what was dropped on the window: one folder, or one file of a registration folder
    /// (e.g. its report.json or registered.obj), opens that registration; other files (source
    /// mesh, target scan, landmark files, any number at once) go to the "New registration"
    /// panel by role (see [`crate::new_registration`]).
    pub fn open_dropped(&mut self, paths: &[PathBuf]) {
        let [p] = paths else {
            self.assign_files(paths);
            return;
        };
        let in_registration = p.parent().is_some_and(|d| d.join("report.json").is_file());
        if p.is_dir() || in_registration {
            let dir = if p.is_dir() { p.clone() } else { p.parent().map(Path::to_path_buf).unwrap_or_default() };
            self.open(&dir);
        } else {
            self.assign_files(paths);
        }
    }

    /// Gives dropped files their roles in the "New registration" panel; errors are shown and
    /// leave the panel as it was.
    fn assign_files(&mut self, paths: &[PathBuf]) {
        if paths.is_empty() {
            return;
        }
        match self.new_reg.assign(paths) {
            Ok(()) => {
                self.error = None;
                self.reveal_new_reg = true;
                self.status = Some(format!("{} file(s) assigned in New registration; press Register", paths.len()));
            }
            Err(e) => {
                self.error = Some(e);
                self.status = None;
            }
        }
    }

    /// Starts the registration of the panel's files in a worker thread (refused while one runs).
    pub fn start_registration(&mut self) {
        if self.register_job.is_some() {
            return;
        }
        match self.new_reg.request().and_then(RegisterJob::start) {
            Ok(job) => {
                self.error = None;
                self.status = Some(format!("registering into {}", job.request.out.display()));
                self.register_job = Some(job);
            }
            Err(e) => self.error = Some(e),
        }
    }

    /// Collects a finished new registration: opens its folder, or shows why it failed.
    fn poll_registration(&mut self, ctx: &egui::Context) {
        let Some(job) = &self.register_job else { return };
        match job.worker.try_result() {
            None => ctx.request_repaint_after(std::time::Duration::from_millis(50)),
            Some(r) => {
                let secs = job.worker.started.elapsed().as_secs_f64();
                self.register_job = None;
                match r {
                    Ok(dir) => {
                        self.open(&dir);
                        self.new_reg.out_edited = false;
                        self.new_reg.refresh_out();
                        if self.error.is_none() {
                            self.status = Some(format!("registered in {secs:.1} s; opened {}", dir.display()));
                        }
                    }
                    Err(e) => {
                        self.error = Some(format!("registration failed: {e}"));
                        self.status = None;
                    }
                }
                ctx.request_repaint();
            }
        }
    }

    /// The "New registration" panel: the input files, the output folder, Register.
    fn new_registration_panel(&mut self, ui: &mut egui::Ui) {
        let reveal = std::mem::take(&mut self.reveal_new_reg).then_some(true);
        egui::CollapsingHeader::new("New registration").default_open(self.scene.is_none()).open(reveal).show(ui, |ui| {
            ui.weak("Drop source mesh + target scan + landmark files on the window, or type the paths.");
            let nr = &mut self.new_reg;
            let mut target_changed = false;
            let mut browse: Option<(Pick, PathBuf)> = None;
            egui::Grid::new("new_registration").num_columns(3).show(ui, |ui| {
                for (label, field, pick) in [
                    ("Source mesh:", &mut nr.source, Pick::Source),
                    ("Target scan:", &mut nr.target, Pick::Target),
                    ("Source landmarks:", &mut nr.source_landmarks, Pick::SourceLandmarks),
                    ("Target landmarks (optional):", &mut nr.target_landmarks, Pick::TargetLandmarks),
                ] {
                    let l = ui.label(label);
                    let r = ui.text_edit_singleline(field).labelled_by(l.id);
                    target_changed |= label == "Target scan:" && r.changed();
                    if ui.button("Browse…").on_hover_text(format!("Pick the {}", label.trim_end_matches(':').to_lowercase())).clicked() {
                        browse = Some((pick, PathBuf::from(field.trim())));
                    }
                    ui.end_row();
                }
                let l = ui.label("Output folder:");
                if ui.text_edit_singleline(&mut nr.out).labelled_by(l.id).changed() {
                    nr.out_edited = true;
                }
                if ui.button("Browse…").on_hover_text("Pick the output folder").clicked() {
                    browse = Some((Pick::OutFolder, PathBuf::from(nr.out.trim())));
                }
                ui.end_row();
            });
            if let Some((pick, start)) = browse {
                self.open_picker(pick, &start);
            }
            let nr = &mut self.new_reg;
            if target_changed {
                nr.refresh_out();
            }
            if let Some(n) = &nr.choice_note {
                ui.weak(n.as_str());
            }
            let running = self.register_job.is_some();
            ui.horizontal(|ui| {
                if ui.add_enabled(!running, egui::Button::new("Swap source/target")).clicked() {
                    self.new_reg.swap();
                }
                if ui.add_enabled(!running, egui::Button::new("Register")).clicked() {
                    self.start_registration();
                }
            });
            if let Some(job) = &self.register_job {
                ui.horizontal(|ui| {
                    ui.spinner();
                    ui.label(format!("Registering: {} ({:.1} s)", job.worker.stage(), job.worker.started.elapsed().as_secs_f64()));
                });
            }
        });
    }

    /// The close-with-unsaved-changes prompt.
    fn close_prompt(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        let dirty = self.scene.as_ref().is_some_and(|s| s.dirty);
        if ctx.input(|i| i.viewport().close_requested()) && dirty && !self.close_confirmed {
            ctx.send_viewport_cmd(egui::ViewportCommand::CancelClose);
            self.confirm_close = true;
        }
        if !self.confirm_close {
            return;
        }
        egui::Modal::new(egui::Id::unique("confirm_close")).show(&ctx, |ui| {
            ui.strong("The landmarks have unsaved changes");
            if let Some(s) = &self.scene {
                ui.label(format!("They are autosaved in {} and offered when this folder is opened again.", s.autosave_path().display()));
            }
            ui.horizontal(|ui| {
                if ui.button("Save and close").clicked() {
                    self.save();
                    if self.scene.as_ref().is_some_and(|s| !s.dirty) {
                        self.close_confirmed = true;
                        ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                    }
                    self.confirm_close = false;
                }
                if ui.button("Close without saving").clicked() {
                    self.close_confirmed = true;
                    self.confirm_close = false;
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
                if ui.button("Cancel").clicked() {
                    self.confirm_close = false;
                }
            });
        });
    }

    /// With the confidence or provenance shading: the fitted vertex under the pointer
    /// ([`ViewerApp::hovered_vertex`], whose values the view shows beside the pointer).
    fn quality_hover(&mut self, response: &egui::Response, rect: Rect) {
        self.hovered_vertex = None;
        let (w, h) = (rect.width().max(1.0), rect.height().max(1.0));
        let Some(scene) = self.scene.as_mut() else { return };
        if !matches!(scene.view.shading, Shading::Confidence | Shading::Provenance) || !scene.view.layer(Layer::Fitted).visible || scene.quality.is_none() {
            return;
        }
        let Some(p) = response.hover_pos() else { return };
        let local = p - rect.min;
        let (o, d) = self.camera.ray(local.x, local.y, w, h);
        self.hovered_vertex = scene.fitted_vertex_at(o, d);
    }

    /// Opens the in-window file picker for `what`, starting at `start` (or its folder).
    pub fn open_picker(&mut self, what: Pick, start: &Path) {
        let dir = if start.is_dir() { Some(start.to_path_buf()) } else { start.parent().filter(|p| p.is_dir()).map(Path::to_path_buf) };
        let dialog = if what.folder() { egui_file::FileDialog::select_folder() } else { egui_file::FileDialog::open_file() };
        let mut dialog = dialog.open_button_text("Choose".into()).title(what.title());
        if let Some(d) = dir {
            dialog = dialog.initial_path(d);
        }
        dialog.open();
        self.picker = Some((what, dialog));
    }

    /// Shows the file picker while it is open and applies what was picked.
    fn picker_frame(&mut self, ctx: &egui::Context) {
        let Some((what, dialog)) = self.picker.as_mut() else { return };
        dialog.show(ctx);
        let what = *what;
        match dialog.state() {
            egui_file::State::Open => return,
            egui_file::State::Selected => {
                if let Some(p) = dialog.path().map(Path::to_path_buf) {
                    self.picked(what, p);
                }
            }
            _ => {}
        }
        self.picker = None;
    }

    /// Puts a picked path into its field (opening a picked registration folder).
    pub fn picked(&mut self, what: Pick, p: PathBuf) {
        let text = p.display().to_string();
        let nr = &mut self.new_reg;
        match what {
            Pick::OpenFolder => self.open(&p),
            Pick::Source => nr.source = text,
            Pick::Target => {
                nr.target = text;
                nr.refresh_out();
            }
            Pick::SourceLandmarks => nr.source_landmarks = text,
            Pick::TargetLandmarks => nr.target_landmarks = text,
            Pick::OutFolder => {
                nr.out = text;
                nr.out_edited = true;
            }
        }
    }

    /// Legend of the fitted layer's colouring: the heatmap's, the confidence's or the provenance's.
    fn legend(&self, ui: &egui::Ui, rect: Rect) {
        let Some(s) = &self.scene else { return };
        match s.view.shading {
            Shading::Confidence if s.quality.is_some() => return confidence_legend(ui, rect),
            Shading::Provenance => {
                if let Some(q) = &s.quality {
                    provenance_legend(ui, rect, q);
                }
                return;
            }
            _ => {}
        }
        let Some(range) = s.heat_range_abs().filter(|_| s.view.shading == Shading::Heatmap && s.heatmap.is_some()) else { return };
        let d = s.target_diagonal();
        let painter = ui.painter();
        let (w, h) = (260.0, 14.0);
        let origin = rect.left_bottom() + egui::vec2(16.0, -44.0);
        painter.rect_filled(Rect::from_min_size(origin - egui::vec2(8.0, 22.0), egui::vec2(w + 16.0, h + 50.0)), 4.0, Color32::from_black_alpha(170));
        let n = 48;
        for k in 0..n {
            let c = crate::heatmap::colormap((k as f32 + 0.5) / n as f32);
            let x0 = origin.x + w * k as f32 / n as f32;
            let r = Rect::from_min_max(pos2(x0, origin.y), pos2(x0 + w / n as f32 + 0.5, origin.y + h));
            painter.rect_filled(r, 0.0, Color32::from(egui::Rgba::from_rgb(c[0], c[1], c[2])));
        }
        let font = egui::FontId::proportional(12.0);
        painter.text(origin - egui::vec2(0.0, 4.0), egui::Align2::LEFT_BOTTOM, "distance to the scan (scan units; % of D)", font.clone(), Color32::WHITE);
        for f in [0.0, 0.5, 1.0] {
            let v = f * range;
            let label = if f == 0.0 { "0".to_string() } else { format!("{}{v:.3e}\n{:.3} %", if f == 1.0 { "≥" } else { "" }, 100.0 * v / d) };
            let align = if f == 0.0 {
                egui::Align2::LEFT_TOP
            } else if f == 1.0 {
                egui::Align2::RIGHT_TOP
            } else {
                egui::Align2::CENTER_TOP
            };
            painter.text(pos2(origin.x + w * f as f32, origin.y + h + 2.0), align, label, font.clone(), Color32::WHITE);
        }
    }

    /// One frame's bookkeeping before the panels: background results, animation clock, drops.
    fn before_frame(&mut self, ui: &mut egui::Ui) {
        let dropped: Vec<PathBuf> = ui.input(|i| i.raw.dropped_files.iter().map(|f| f.path().to_path_buf()).collect());
        if !dropped.is_empty() {
            self.open_dropped(&dropped);
        }
        self.poll_registration(ui.ctx());
        let dt = ui.input(|i| i.stable_dt).min(0.1) as f64;
        let playing = self.playing;
        if let Some(s) = self.scene.as_mut() {
            if playing && let Some(a) = &s.animation {
                let dur = a.duration();
                let t = s.anim_time.unwrap_or(0.0) + dt;
                s.set_anim_time(Some(if t > dur { 0.0 } else { t }));
                ui.ctx().request_repaint();
            }
            if s.poll() {
                ui.ctx().request_repaint_after(std::time::Duration::from_millis(30));
            }
        }
    }

    /// With `FR_VIEWER_TIME_TO_FIRST_FRAME` set, prints (once) the seconds from the process start
    /// to the first frame showing the scene being presented (measured at the start of the
    /// following frame, which eframe runs after presenting); with the value `exit`, then closes.
    fn report_first_frame(&mut self, ui: &egui::Ui, scene_drawn: bool) {
        let Some(t0) = self.first_frame_clock else { return };
        if self.printed_first_frame {
            self.first_frame_clock = None;
            println!("{}", serde_json::json!({"time_to_first_frame_s": t0.elapsed().as_secs_f64()}));
            if std::env::var("FR_VIEWER_TIME_TO_FIRST_FRAME").is_ok_and(|v| v == "exit") {
                ui.ctx().send_viewport_cmd(egui::ViewportCommand::Close);
            }
        } else if scene_drawn {
            self.printed_first_frame = true;
            ui.ctx().request_repaint();
        }
    }
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let presented = self.printed_first_frame;
        self.before_frame(ui);
        self.shortcuts(ui);
        egui::Panel::left("side").default_size(340.0).show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| self.side_panel(ui));
        });
        egui::CentralPanel::default().frame(egui::Frame::NONE).show(ui, |ui| self.central(ui));
        if std::mem::take(&mut self.edit_finished_pending) {
            self.edit_finished();
            ui.ctx().request_repaint();
        }
        if ui.input(|i| !i.raw.hovered_files.is_empty())
            && let Some(r) = self.view_rect
        {
            ui.painter().rect_filled(r, 0.0, Color32::from_black_alpha(160));
            ui.painter().text(
                r.center(),
                egui::Align2::CENTER_CENTER,
                "Drop a registration folder (or a file in it) to open it,\nor source + target + landmark files for a new registration",
                egui::FontId::proportional(20.0),
                Color32::WHITE,
            );
        }
        self.picker_frame(&ui.ctx().clone());
        self.close_prompt(ui);
        let drawn = self.scene.is_some() && self.gfx.as_ref().is_some_and(|g| g.texture.is_some());
        let _ = presented;
        self.report_first_frame(ui, drawn);
    }
}

/// The registration's headline (quality.json's `summary`): the surface error before the final
/// projection, the provenance shares, the worst landmark, the warnings.
fn quality_summary(ui: &mut egui::Ui, s: &serde_json::Value) {
    ui.strong("Quality");
    let pct = |v: &serde_json::Value| v.as_f64().map_or("?".to_string(), |x| format!("{:.4} %", 100.0 * x));
    ui.label(format!(
        "Surface error before the final projection: median {} of D, p95 {}",
        pct(&s["surface_error_before_projection"]["median"]),
        pct(&s["surface_error_before_projection"]["p95"])
    ));
    ui.label(format!("After the final projection: median {} of D", pct(&s["surface_error_after_projection"]["median"])));
    let share = |k: &str| s[k].as_f64().map_or("?".to_string(), |x| format!("{:.1} %", 100.0 * x));
    ui.label(format!("Fitted {} / filled {} / rejected {}", share("fitted_share"), share("filled_share"), share("rejected_share")));
    if let (Some(n), Some(c)) = (s["worst_landmark"]["name"].as_str(), s["worst_landmark"]["confidence"].as_f64()) {
        ui.label(format!("Worst landmark: {n} (confidence {c:.2})"));
    }
    for w in s["warnings"].as_array().into_iter().flatten().filter_map(|w| w.as_str()) {
        ui.colored_label(Color32::from_rgb(240, 190, 60), format!("Warning: {w}"));
    }
    ui.separator();
}

/// A dark box at the view's lower left for a legend of `size` (points); returns its content origin.
fn legend_box(ui: &egui::Ui, rect: Rect, size: egui::Vec2) -> egui::Pos2 {
    let origin = rect.left_bottom() + egui::vec2(16.0, -16.0 - size.y);
    ui.painter().rect_filled(Rect::from_min_size(origin - egui::vec2(8.0, 8.0), size + egui::vec2(16.0, 16.0)), 4.0, Color32::from_black_alpha(170));
    origin
}

/// Confidence legend: the ramp from 0 to 1.
fn confidence_legend(ui: &egui::Ui, rect: Rect) {
    let (w, h) = (260.0, 14.0);
    let origin = legend_box(ui, rect, egui::vec2(w, h + 36.0));
    let painter = ui.painter();
    let font = egui::FontId::proportional(12.0);
    painter.text(origin, egui::Align2::LEFT_TOP, "confidence of the fit", font.clone(), Color32::WHITE);
    let bar = origin + egui::vec2(0.0, 18.0);
    let n = 48;
    for k in 0..n {
        let c = crate::quality::confidence_color((k as f64 + 0.5) / n as f64);
        let x0 = bar.x + w * k as f32 / n as f32;
        painter.rect_filled(
            Rect::from_min_max(pos2(x0, bar.y), pos2(x0 + w / n as f32 + 0.5, bar.y + h)),
            0.0,
            Color32::from(egui::Rgba::from_rgb(c[0], c[1], c[2])),
        );
    }
    for (f, label, align) in [(0.0, "0", egui::Align2::LEFT_TOP), (0.5, "0.5", egui::Align2::CENTER_TOP), (1.0, "1", egui::Align2::RIGHT_TOP)] {
        painter.text(pos2(bar.x + w * f, bar.y + h + 2.0), align, label, font.clone(), Color32::WHITE);
    }
}

/// Provenance legend: one swatch per kind with its share.
fn provenance_legend(ui: &egui::Ui, rect: Rect, q: &crate::quality::VertexQuality) {
    let counts = q.counts();
    let n = q.provenance.len().max(1) as f64;
    let origin = legend_box(ui, rect, egui::vec2(250.0, 3.0 * 18.0));
    let painter = ui.painter();
    for (k, p) in fr_core::quality::Provenance::ALL.into_iter().enumerate() {
        let y = origin.y + 18.0 * k as f32;
        let c = crate::quality::provenance_color(p);
        painter.rect_filled(Rect::from_min_size(pos2(origin.x, y + 2.0), egui::vec2(12.0, 12.0)), 2.0, Color32::from(egui::Rgba::from_rgb(c[0], c[1], c[2])));
        let text = format!("{} {:.1} %", crate::quality::provenance_label(p), 100.0 * counts[k] as f64 / n);
        painter.text(pos2(origin.x + 18.0, y), egui::Align2::LEFT_TOP, text, egui::FontId::proportional(12.0), Color32::WHITE);
    }
}
