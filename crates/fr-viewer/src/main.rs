//! fr-viewer: a window onto an `fr register` output folder.
//!
//! For now it opens a registration folder (`fr-viewer DIR`), reads its report and landmarks with
//! fr-core, and shows the figures; the wgpu 3-D view with landmark dragging follows in its own
//! issue. Loading errors are shown in the window, never panics.

use std::path::PathBuf;

use eframe::egui;

/// What the window shows: the loaded registration or the error that prevented it.
struct ViewerApp {
    dir: Option<PathBuf>,
    state: Result<Summary, String>,
}

/// The figures read from a registration folder.
struct Summary {
    fitted_vertices: usize,
    landmarks: usize,
    report: serde_json::Value,
}

fn load(dir: &std::path::Path) -> Result<Summary, String> {
    let fitted = fr_core::io::read_mesh(dir.join("registered.obj"), &fr_core::io::Limits::default()).map_err(|e| e.to_string())?;
    let landmarks = fr_core::io::read_target_landmarks(dir.join("landmarks_target.json")).map_err(|e| e.to_string())?;
    let report: serde_json::Value = fr_core::io::read_json(dir.join("report.json")).map_err(|e| e.to_string())?;
    Ok(Summary { fitted_vertices: fitted.positions.len(), landmarks: landmarks.len(), report })
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        egui::CentralPanel::default().show(ui, |ui| {
            ui.heading("fr-viewer");
            match (&self.dir, &self.state) {
                (None, _) => {
                    ui.label("Open a registration folder: fr-viewer DIR (the --out folder of fr register).");
                }
                (Some(d), Err(e)) => {
                    ui.colored_label(egui::Color32::RED, format!("Cannot open {}: {e}", d.display()));
                }
                (Some(d), Ok(s)) => {
                    ui.label(format!("Registration: {}", d.display()));
                    ui.label(format!("Fitted mesh: {} vertices; {} landmarks", s.fitted_vertices, s.landmarks));
                    let r = &s.report["registration"];
                    let e = &r["surface_error"];
                    ui.label(format!(
                        "Surface error: median {:.4} % D, mean {:.4} % D, p95 {:.4} % D over {} face-area vertices",
                        e["median"].as_f64().unwrap_or(f64::NAN) * 100.0,
                        e["mean"].as_f64().unwrap_or(f64::NAN) * 100.0,
                        e["p95"].as_f64().unwrap_or(f64::NAN) * 100.0,
                        e["count"].as_u64().unwrap_or(0)
                    ));
                    ui.label(format!("Total time: {:.2} s", s.report["total_seconds"].as_f64().unwrap_or(f64::NAN)));
                }
            }
        });
    }
}

fn main() -> eframe::Result<()> {
    let dir = std::env::args_os().nth(1).map(PathBuf::from);
    let state = match &dir {
        Some(d) => load(d),
        None => Err("no folder given".into()),
    };
    let options = eframe::NativeOptions { viewport: egui::ViewportBuilder::default().with_inner_size([900.0, 600.0]), ..Default::default() };
    eframe::run_native("fr-viewer", options, Box::new(move |_cc| Ok(Box::new(ViewerApp { dir, state }))))
}
