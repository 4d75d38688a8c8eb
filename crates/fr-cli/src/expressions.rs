//! `fr expressions`: a person's own blendshapes from an expression scan session — the neutral
//! registered (or reused), each expression scan tracked from the neutral fit, one morph target
//! per scan on the fitted neutral.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use fr_core::Mesh;
use fr_core::animation::{RetargetParams, RetargetReport, retarget};
use fr_core::basis::ShapeBasis;
use fr_core::bvh::Bvh;
use fr_core::correspondence::SurfaceTarget;
use fr_core::io;
use fr_core::texture::{RgbaImage, SurfaceColour};
use fr_core::track::{ColourCloud, Feature, TextureCue, TrackParams, TrackReport, TrackSource, texture_features, track};
use serde::Serialize;

use crate::common::{Run, same_file, usage};

/// The bundled ICT face's expression blendshapes: the default prior when the source is the
/// bundled ICT neutral.
const ICT_EXPRESSIONS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets/ict_face/ict_face_expressions.glb");

/// Arguments of `fr expressions`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExpressionsArgs {
    /// Source face mesh (.obj, .glb/.gltf or .ply), as for `fr register`.
    #[arg(long, value_name = "SRC")]
    pub src: PathBuf,
    /// Source landmarks, as for `fr register`.
    #[arg(long, value_name = "SRC_LM.json")]
    pub src_landmarks: PathBuf,
    /// The session's neutral scan: registered as `fr register` does (unless --registered).
    #[arg(long, value_name = "NEUTRAL_SCAN")]
    pub neutral: PathBuf,
    /// Reuse an existing `fr register --out` folder of the neutral scan (its registered.obj, and
    /// its texture.png with --texture) instead of registering it again.
    #[arg(long, value_name = "DIR")]
    pub registered: Option<PathBuf>,
    /// An expression scan of the same person, NAME=SCAN (NAME: letters, digits, '_' and '-';
    /// it names the morph target and the output folder). Repeat for each expression.
    #[arg(long = "scan", value_name = "NAME=SCAN", required = true)]
    pub scans: Vec<String>,
    /// The source's expression blendshapes (a GLB whose morph targets are on the source's
    /// vertices): the prior of what faces do. Default: the bundled ICT blendshapes when the
    /// source is the bundled ICT neutral; otherwise without it the expressions are fitted as a
    /// smooth free deformation.
    #[arg(long, value_name = "BASIS.glb")]
    pub src_basis: Option<PathBuf>,
    /// Output folder (created if missing): registered.obj, blendshapes.glb, NAME/registered.obj,
    /// report.json (and what `fr register` writes for the neutral).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Tracking parameters as JSON (any subset of the fields of fr-core's `TrackParams`);
    /// unknown fields are refused. The parameters used are written in report.json.
    #[arg(long, value_name = "PARAMS.json")]
    pub config: Option<PathBuf>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    /// Texture transfer of the neutral (--texture and its options), as `fr register` does.
    #[command(flatten)]
    pub texture: crate::texture::TextureOpts,
}

/// One scan's section of the report.
#[derive(Serialize)]
struct ScanSection {
    name: String,
    scan: String,
    /// "tracked", "rejected" (see tracking.warnings) or "failed" (see error).
    status: &'static str,
    error: Option<String>,
    /// Reading and cleaning the scan, seconds.
    read_seconds: f64,
    tracking: Option<TrackReport>,
    /// Output folder of this scan's fit (NAME/registered.obj), null when not written.
    output: Option<String>,
}

#[derive(Serialize)]
struct Report {
    #[serde(flatten)]
    run: Run,
    outputs: Vec<String>,
    /// The prior used: the blendshape file, or null (smooth free deformation).
    prior: Option<String>,
    /// Modes of the prior.
    prior_modes: usize,
    /// How the prior was carried onto the fitted neutral.
    prior_transfer: Option<RetargetReport>,
    params: TrackParams,
    /// The neutral's registration: the `fr register` report (its own or the reused folder's).
    neutral_registration: serde_json::Value,
    /// Registering (or reading) the neutral, seconds.
    neutral_seconds: f64,
    /// Tracking every scan after the neutral registration (reading the scans, the prior's
    /// transfer and the tracking), seconds.
    tracking_seconds: f64,
    scans: Vec<ScanSection>,
    /// Scans tracked and written as morph targets.
    tracked: usize,
    /// Scans rejected or failed.
    not_tracked: usize,
    warnings: Vec<String>,
    total_seconds: f64,
}

/// Parses the --scan pairs: NAME=SCAN, names unique and safe as folder names, files present.
fn parse_scans(pairs: &[String]) -> Result<Vec<(String, PathBuf)>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for p in pairs {
        let Some((name, path)) = p.split_once('=') else {
            return Err(usage(format!("--scan {p}: expected NAME=SCAN")));
        };
        if name.is_empty() || name.len() > 64 || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            return Err(usage(format!("--scan {p}: NAME must be 1-64 letters, digits, '_' or '-'")));
        }
        if path.is_empty() {
            return Err(usage(format!("--scan {p}: no scan file after '='")));
        }
        if !seen.insert(name.to_string()) {
            return Err(usage(format!("--scan {p}: the name {name:?} is given twice")));
        }
        let path = PathBuf::from(path);
        if !path.is_file() {
            return Err(usage(format!("--scan {p}: {} not found", path.display())));
        }
        out.push((name.to_string(), path));
    }
    Ok(out)
}

/// Checks the plain arguments before any work: files present, --out a folder that overwrites no
/// input.
fn check_args(args: &ExpressionsArgs, scans: &[(String, PathBuf)]) -> Result<()> {
    let mut files: Vec<(&str, &Path)> = vec![("--src", &args.src), ("--src-landmarks", &args.src_landmarks), ("--neutral", &args.neutral)];
    files.extend(args.src_basis.as_deref().map(|p| ("--src-basis", p)));
    files.extend(args.config.as_deref().map(|p| ("--config", p)));
    for (flag, p) in &files {
        if !p.is_file() {
            return Err(usage(format!("{flag} {}: file not found", p.display())));
        }
    }
    if let Some(d) = &args.registered {
        if !d.join("registered.obj").is_file() {
            return Err(usage(format!("--registered {}: not an `fr register` output folder (no registered.obj)", d.display())));
        }
        if same_file(d, &args.out) {
            return Err(usage(format!("--out {}: must not be the --registered folder", args.out.display())));
        }
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", args.out.display())));
    }
    let inputs: Vec<&Path> = files.iter().map(|(_, p)| *p).chain(scans.iter().map(|(_, p)| p.as_path())).collect();
    let mut outputs: Vec<PathBuf> =
        ["registered.obj", "registered.mtl", "registered.glb", "blendshapes.glb", "report.json", "texture.png", "texture_coverage.png"]
            .iter()
            .map(|n| args.out.join(n))
            .collect();
    outputs.extend(scans.iter().map(|(n, _)| args.out.join(n).join("registered.obj")));
    for o in &outputs {
        if let Some(i) = inputs.iter().find(|i| same_file(i, o)) {
            return Err(usage(format!("--out {}: would overwrite the input {}", args.out.display(), i.display())));
        }
    }
    Ok(())
}

/// Runs `fr expressions`.
pub fn run(args: &ExpressionsArgs, started: Instant) -> Result<()> {
    let scans = parse_scans(&args.scans)?;
    check_args(args, &scans)?;
    let limits = io::Limits::default();
    let params: TrackParams = match &args.config {
        Some(p) => io::read_json(p)?,
        None => TrackParams::default(),
    };
    params.check(&args.config.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "track parameters".into()))?;
    let source = io::read_mesh(&args.src, &limits)?;
    let prior_path = prior_file(args, &source, &limits)?;
    let prior = prior_path.as_ref().map(|p| io::read_shape_basis(p, source.positions.len(), &limits)).transpose()?;
    let mut scan_meshes = Vec::with_capacity(scans.len());
    for (name, path) in &scans {
        let t = Instant::now();
        let mesh = io::read_mesh(path, &limits).with_context(|| format!("--scan {name}={}", path.display()))?;
        let cleaned = fr_core::clean::clean(&mesh, &Default::default(), &path.display().to_string())?;
        let image = scan_texture(&cleaned.mesh, &limits);
        scan_meshes.push((cleaned.mesh, image, t.elapsed().as_secs_f64()));
    }

    let t_neutral = Instant::now();
    let (fitted, neutral_report) = neutral_fit(args, &source, &limits, started)?;
    let neutral_seconds = t_neutral.elapsed().as_secs_f64();

    let t_track = Instant::now();
    let neutral_scan = fr_core::clean::clean(&io::read_mesh(&args.neutral, &limits)?, &Default::default(), &args.neutral.display().to_string())?.mesh;
    let face = face_mask(&fitted, &neutral_scan);
    let neutral_image = scan_texture(&neutral_scan, &limits);
    let use_texture = params.prior.texture_weight > 0.0 || params.local.texture_weight > 0.0;
    let features = neutral_features(&fitted, &face, &neutral_scan, neutral_image.as_ref().filter(|_| use_texture), &params);
    let (carried, transfer) = match &prior {
        Some(b) => {
            let (deltas, rep) = retarget(&source, &fitted, &b.deltas, &RetargetParams::default())?;
            (Some(ShapeBasis { names: b.names.clone(), deltas }), Some(rep))
        }
        None => (None, None),
    };
    let ts = TrackSource { neutral: &fitted, prior: carried.as_ref(), face: &face };
    let mut sections = Vec::new();
    let mut targets = Vec::new();
    for ((name, path), (mesh, image, read_seconds)) in scans.iter().zip(&scan_meshes) {
        let features = features.as_deref().filter(|_| image.is_some());
        let (section, result) = track_one(name, path, mesh, image.as_ref(), features, *read_seconds, &ts, &params);
        if let Some(t) = result {
            targets.push((name.clone(), t));
        }
        sections.push(section);
    }
    let tracking_seconds = t_track.elapsed().as_secs_f64();
    write_outputs(args, &fitted, prior_path, transfer, params, neutral_report, neutral_seconds, tracking_seconds, sections, targets, started)
}

/// The prior's file: --src-basis, else the bundled ICT blendshapes when the source is the bundled
/// ICT neutral (same vertices), else none.
fn prior_file(args: &ExpressionsArgs, source: &Mesh, limits: &io::Limits) -> Result<Option<PathBuf>> {
    if let Some(p) = &args.src_basis {
        return Ok(Some(p.clone()));
    }
    let bundled = PathBuf::from(ICT_EXPRESSIONS);
    let Ok(ict) = io::read_mesh(&bundled, limits) else { return Ok(None) };
    let diag = source.bounds().diagonal();
    let same = ict.positions.len() == source.positions.len() && ict.positions.iter().zip(&source.positions).all(|(a, b)| a.distance(*b) <= 1e-6 * diag);
    Ok(same.then_some(bundled))
}

/// The fitted neutral and its registration report: `fr register` run into --out, or the
/// --registered folder read (and its registered.obj, texture with --texture, copied to --out).
fn neutral_fit(args: &ExpressionsArgs, source: &Mesh, limits: &io::Limits, started: Instant) -> Result<(Mesh, serde_json::Value)> {
    let dir = match &args.registered {
        Some(d) => d.clone(),
        None => {
            let reg = crate::register::RegisterArgs {
                src: args.src.clone(),
                tgt: args.neutral.clone(),
                src_landmarks: args.src_landmarks.clone(),
                tgt_landmarks: None,
                src_basis: Vec::new(),
                mode: crate::register::ModeArg::Refined,
                out: args.out.clone(),
                config: None,
                // The tracker's own prior (the blendshapes) starts from a neutral fitted without
                // the face prior: with it the tracked lids do not close (see the closing note).
                no_prior: true,
                prior_cache: None,
                confidence_colors: false,
                quiet: true,
                texture: args.texture.clone(),
            };
            crate::register::run(&reg, started)?;
            args.out.clone()
        }
    };
    let obj = dir.join("registered.obj");
    let fitted = io::read_mesh(&obj, limits).with_context(|| format!("--registered {}", dir.display()))?;
    if fitted.triangles != source.triangles {
        return Err(usage(format!("--registered {}: its registered.obj is not the source registered (other triangles)", dir.display())));
    }
    let report: serde_json::Value = io::read_json(dir.join("report.json")).unwrap_or(serde_json::Value::Null);
    if args.registered.is_some() {
        std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
        copy_registered(args, &dir, &fitted)?;
    }
    Ok((fitted, report))
}

/// Writes the reused neutral fit into --out: registered.obj, and with --texture the folder's
/// texture.png beside it.
fn copy_registered(args: &ExpressionsArgs, dir: &Path, fitted: &Mesh) -> Result<()> {
    if !args.texture.texture {
        return Ok(io::write_obj(args.out.join("registered.obj"), fitted, None)?);
    }
    let png = dir.join("texture.png");
    let bytes =
        std::fs::read(&png).map_err(|_| usage(format!("--registered {}: --texture needs its texture.png (run fr register with --texture)", dir.display())))?;
    io::write_atomic(args.out.join("texture.png"), &bytes)?;
    let material = io::ObjMaterial { name: "fitted_face".into(), texture_file: Some("texture.png".into()) };
    Ok(io::write_obj(args.out.join("registered.obj"), fitted, Some(&material))?)
}

/// The fitted neutral's vertices on the neutral scan (within 1 % of its diagonal, off its border).
fn face_mask(fitted: &Mesh, scan: &Mesh) -> Vec<bool> {
    let bvh = Bvh::from_mesh(scan);
    let border = scan.border_vertices();
    fr_core::metrics::surface_error(&fitted.positions, &bvh, &scan.triangles, &border, 0.01, scan.bounds().diagonal()).face_area
}

/// A scan's texture image, when it has one (and UVs) that can be read.
fn scan_texture(mesh: &Mesh, limits: &io::Limits) -> Option<RgbaImage> {
    mesh.uv.as_ref()?;
    io::load_texture(mesh.texture.as_ref()?, limits).ok()
}

/// Points of the surface sampled per triangle for the texture matches (n² per triangle).
const COLOUR_GRID: usize = 3;

/// The neutral's texture features (see fr-core's `track`), when the neutral scan is textured.
fn neutral_features(fitted: &Mesh, face: &[bool], scan: &Mesh, image: Option<&RgbaImage>, params: &TrackParams) -> Option<Vec<Feature>> {
    let colour = SurfaceColour::new(scan, image?)?;
    let cloud = ColourCloud::new(&colour, COLOUR_GRID);
    let bvh = Bvh::from_mesh(scan);
    let normals = scan.face_normals();
    let border = scan.border_vertices();
    let target = SurfaceTarget { mesh: scan, bvh: &bvh, face_normals: &normals, border: &border };
    let candidates: Vec<u32> = (0..fitted.positions.len() as u32).filter(|&v| face[v as usize]).collect();
    Some(texture_features(&fitted.positions, &candidates, &target, &colour, &cloud, params))
}

/// Tracks one scan: its report section, and the tracked result when accepted.
#[allow(clippy::too_many_arguments)]
fn track_one(
    name: &str,
    path: &Path,
    mesh: &Mesh,
    image: Option<&RgbaImage>,
    features: Option<&[Feature]>,
    read_seconds: f64,
    ts: &TrackSource,
    params: &TrackParams,
) -> (ScanSection, Option<fr_core::track::Tracked>) {
    let bvh = Bvh::from_mesh(mesh);
    let normals = mesh.face_normals();
    let border = mesh.border_vertices();
    let target = SurfaceTarget { mesh, bvh: &bvh, face_normals: &normals, border: &border };
    let mut section =
        ScanSection { name: name.to_string(), scan: path.display().to_string(), status: "failed", error: None, read_seconds, tracking: None, output: None };
    let colour = image.and_then(|i| SurfaceColour::new(mesh, i));
    let cloud = features.and(colour.as_ref()).map(|c| ColourCloud::new(c, COLOUR_GRID));
    let cue = features.zip(cloud.as_ref()).map(|(features, cloud)| TextureCue { features, cloud });
    match track(ts, &target, cue.as_ref(), params) {
        Ok(t) => {
            section.status = if t.report.accepted { "tracked" } else { "rejected" };
            section.tracking = Some(t.report.clone());
            (section, t.report.accepted.then_some(t))
        }
        Err(e) => {
            section.error = Some(e.to_string());
            (section, None)
        }
    }
}

/// Writes blendshapes.glb, NAME/registered.obj and report.json, and says on stderr what was
/// tracked and what was not.
#[allow(clippy::too_many_arguments)]
fn write_outputs(
    args: &ExpressionsArgs,
    fitted: &Mesh,
    prior: Option<PathBuf>,
    transfer: Option<RetargetReport>,
    params: TrackParams,
    neutral_registration: serde_json::Value,
    neutral_seconds: f64,
    tracking_seconds: f64,
    mut sections: Vec<ScanSection>,
    targets: Vec<(String, fr_core::track::Tracked)>,
    started: Instant,
) -> Result<()> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
    let mut outputs = vec!["registered.obj".to_string()];
    if args.registered.is_none() {
        // What `fr register` wrote for the neutral.
        outputs.extend(["registered.glb", "landmarks_target.json"].map(String::from));
    }
    if args.out.join("texture.png").is_file() && args.texture.texture {
        outputs.push("texture.png".into());
    }
    if !targets.is_empty() {
        let morphs = targets.iter().map(|(n, t)| (n.clone(), t.displacement.clone())).collect();
        let texture_png = texture_png(args, fitted)?;
        io::write_glb(
            args.out.join("blendshapes.glb"),
            fitted,
            &io::GlbOptions { morph_targets: morphs, texture_png, name: Some("blendshapes".into()), ..Default::default() },
        )?;
        outputs.push("blendshapes.glb".into());
    }
    for (name, t) in &targets {
        let dir = args.out.join(name);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create the output folder {}", dir.display()))?;
        io::write_obj(dir.join("registered.obj"), &fitted.with_positions(t.positions.clone()), None)?;
        let rel = format!("{name}/registered.obj");
        if let Some(s) = sections.iter_mut().find(|s| &s.name == name) {
            s.output = Some(rel.clone());
        }
        outputs.push(rel);
    }
    let mut warnings = Vec::new();
    for s in &sections {
        let why = match (&s.error, &s.tracking) {
            (Some(e), _) => e.clone(),
            (None, Some(t)) if !t.accepted => t.warnings.join("; "),
            _ => continue,
        };
        warnings.push(format!("--scan {}: not tracked, left out of blendshapes.glb: {why}", s.name));
    }
    outputs.push("report.json".into());
    let tracked = targets.len();
    let report = Report {
        run: Run::new("expressions"),
        outputs,
        prior: prior.map(|p| p.display().to_string()),
        prior_modes: transfer.as_ref().map_or(0, |t| t.fields),
        prior_transfer: transfer,
        params,
        neutral_registration,
        neutral_seconds,
        tracking_seconds,
        not_tracked: sections.len() - tracked,
        scans: sections,
        tracked,
        warnings,
        total_seconds: started.elapsed().as_secs_f64(),
    };
    io::write_json(args.out.join("report.json"), &report)?;
    for w in &report.warnings {
        eprintln!("fr: warning: {w}");
    }
    if tracked == 0 {
        anyhow::bail!("no expression scan was tracked (see {})", args.out.join("report.json").display());
    }
    if !args.quiet {
        eprintln!(
            "fr: tracked {tracked} of {} expression scans in {:.2} s after the neutral ({:.2} s); outputs in {}",
            report.scans.len(),
            tracking_seconds,
            neutral_seconds,
            args.out.display()
        );
    }
    Ok(())
}

/// With --texture, the neutral's texture.png (as written into --out) to embed in the GLB.
fn texture_png(args: &ExpressionsArgs, fitted: &Mesh) -> Result<Option<Vec<u8>>> {
    let png = args.out.join("texture.png");
    if !args.texture.texture || fitted.uv.is_none() || !png.is_file() {
        return Ok(None);
    }
    Ok(Some(std::fs::read(&png).with_context(|| format!("cannot read back {}", png.display()))?))
}
