//! `fr-viewer [DIR]`: opens the `--out` folder of `fr register`.

use std::path::PathBuf;

use eframe::egui;

fn main() -> eframe::Result<()> {
    fr_viewer::process_start();
    let dir = std::env::args_os().nth(1).map(PathBuf::from);
    let options = eframe::NativeOptions { viewport: egui::ViewportBuilder::default().with_inner_size([1280.0, 800.0]), ..Default::default() };
    eframe::run_native("fr-viewer", options, Box::new(move |cc| Ok(Box::new(fr_viewer::ViewerApp::new(cc, dir)))))
}
