//! End-to-end: the real window under Xvfb, driven by xdotool: drag a landmark, Ctrl+S, check
//! the saved landmark moved and the saved fitted mesh changed.
//!
//! Needs `Xvfb`, `xdotool` and a wgpu adapter (lavapipe); skipped with a message when one is
//! missing, unless `FR_REQUIRE_GPU_TESTS` is set.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // SIGTERM first, so Xvfb removes its lock file and socket; SIGKILL if it lingers.
        let _ = Command::new("kill").args(["-TERM", &self.0.id().to_string()]).status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(3) {
            if self.0.try_wait().is_ok_and(|s| s.is_some()) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn have(cmd: &str) -> bool {
    Command::new("sh").args(["-c", &format!("command -v {cmd}")]).stdout(Stdio::null()).status().is_ok_and(|s| s.success())
}

fn xdotool(args: &[&str], display: &str) {
    let ok = Command::new("xdotool").args(args).env("DISPLAY", display).status().is_ok_and(|s| s.success());
    assert!(ok, "xdotool {args:?} failed");
}

#[test]
fn drag_a_landmark_in_the_real_window_and_save() {
    let missing: Vec<&str> = ["Xvfb", "xdotool"].into_iter().filter(|c| !have(c)).collect();
    let gpu = fr_viewer::render::Gpu::headless().err();
    if !missing.is_empty() || gpu.is_some() {
        let why = format!("missing {missing:?} {}", gpu.unwrap_or_default());
        assert!(std::env::var_os("FR_REQUIRE_GPU_TESTS").is_none(), "FR_REQUIRE_GPU_TESTS is set: {why}");
        eprintln!("SKIPPED: {why}; install xvfb xdotool mesa-vulkan-drivers or set FR_REQUIRE_GPU_TESTS=1 to make this a failure");
        return;
    }
    let d = common::fresh_dir("xvfb-e2e");
    common::write_small_registration(&d);
    // A display nobody uses: no lock file or socket (an Xvfb killed hard leaves both behind).
    let free = |n: u32| !std::path::Path::new(&format!("/tmp/.X{n}-lock")).exists() && !std::path::Path::new(&format!("/tmp/.X11-unix/X{n}")).exists();
    let n = (0..400).map(|k| 100 + (std::process::id() + k) % 400).find(|&n| free(n)).expect("a free X display number");
    let display = format!(":{n}");
    let _xvfb = KillOnDrop(
        Command::new("Xvfb")
            .args([display.as_str(), "-screen", "0", "1400x900x24", "-nolisten", "tcp"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start Xvfb"),
    );
    let sock = std::path::PathBuf::from(format!("/tmp/.X11-unix/X{n}"));
    let t = Instant::now();
    while !sock.exists() && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut viewer = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_fr-viewer"))
            .arg(&d)
            .env("DISPLAY", &display)
            .env("FR_VIEWER_PRINT_LAYOUT", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start fr-viewer"),
    );
    let stdout = viewer.0.stdout.take().expect("piped stdout");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let layout: serde_json::Value = loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("fr-viewer printed its layout within 60 s");
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
            && v.get("view_rect").is_some()
        {
            break v;
        }
    };
    // Let a few frames render before driving the mouse.
    std::thread::sleep(Duration::from_millis(1500));
    let ppp = layout["pixels_per_point"].as_f64().unwrap_or(1.0);
    let (x, y) = (layout["landmarks"][0][0].as_f64().unwrap() * ppp, layout["landmarks"][0][1].as_f64().unwrap() * ppp);
    let (xi, yi) = (x.round() as i64, y.round() as i64);
    xdotool(&["mousemove", "--sync", &xi.to_string(), &yi.to_string()], &display);
    std::thread::sleep(Duration::from_millis(200));
    xdotool(&["mousedown", "1"], &display);
    for k in 1..=12 {
        std::thread::sleep(Duration::from_millis(60));
        xdotool(&["mousemove", "--sync", &(xi + 3 * k).to_string(), &yi.to_string()], &display);
    }
    std::thread::sleep(Duration::from_millis(200));
    xdotool(&["mouseup", "1"], &display);
    std::thread::sleep(Duration::from_millis(300));
    // Without a window manager nothing gives the window keyboard focus: give it explicitly.
    let out = Command::new("xdotool").args(["search", "--name", "fr-viewer"]).env("DISPLAY", &display).output().expect("xdotool search");
    let id = String::from_utf8_lossy(&out.stdout).lines().next().unwrap_or_default().trim().to_string();
    assert!(!id.is_empty(), "the fr-viewer window is found");
    xdotool(&["windowfocus", "--sync", &id], &display);
    std::thread::sleep(Duration::from_millis(200));
    xdotool(&["key", "ctrl+s"], &display);
    let saved = d.join("landmarks_corrected.json");
    let t = Instant::now();
    while !saved.exists() && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(saved.exists(), "Ctrl+S wrote {}", saved.display());
    let before = fr_core::io::read_target_landmarks(d.join("landmarks_target.json")).unwrap();
    let after = fr_core::io::read_target_landmarks(&saved).unwrap();
    let moved = glam::DVec3::from_array(after[0].position).distance(glam::DVec3::from_array(before[0].position));
    assert!(moved > 1e-3, "the saved landmark moved ({moved})");
    assert!(after[1..].iter().zip(&before[1..]).all(|(a, b)| a.position == b.position), "only the dragged landmark moved");
    let fitted = fr_core::io::read_mesh_default(d.join("registered.obj")).unwrap();
    let edited = fr_core::io::read_mesh_default(d.join("landmarks_corrected.obj")).unwrap();
    let change = fitted.positions.iter().zip(&edited.positions).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
    assert!(change > 1e-4, "the saved fitted mesh changed ({change})");
}
