//! `fr train-markers`, `fr animate`, `fr retarget`: the animation half of the method.
//!
//! Each reads and validates every input before writing anything, writes its output atomically,
//! and writes a JSON report beside it (`OUT` with its extension replaced by `.report.json`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::ValueEnum;
use fr_core::animation::{self, Animator, FoldLayout, Method, RegionSet, RetargetParams, ScaleMode, TrainParams};
use fr_core::io::{self, GlbOptions, MorphAnimation};
use fr_core::{Error, Mesh};
use glam::DVec3;
use serde::Serialize;

use crate::common::{Run, same_file};

/// Marker → boundary method on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// The founding document's A = U V⁺, V' = A⁺ U'.
    Seed,
    /// Ridge-regularised direct map, λ by cross-validation.
    Ridge,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::Seed => Method::Seed,
            MethodArg::Ridge => Method::Ridge,
        }
    }
}

/// Displacement scaling on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScaleArg {
    /// P'ᵢ = P'_rest + (Pᵢ − P_rest), the founding document's way.
    None,
    /// The displacement mapped by the registration's deformation Jacobian at each vertex.
    Jacobian,
    /// The displacement mapped by the rotation and scale of the registration's prior fit (from
    /// its report): identity and expression are additive, so expressions do not stretch with
    /// the face's proportions.
    Prior,
    /// `prior` when the registration's report has a prior fit, `jacobian` otherwise.
    Auto,
}

/// Arguments of `fr train-markers`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Rest (neutral) source mesh.
    #[arg(long, value_name = "SRC")]
    pub rest: PathBuf,
    /// Example frames: a GLB with morph targets (the targets at weight 1 are the training
    /// frames; its animation's frames, if any, are held out and measured), or a folder of OBJ
    /// frames sharing the rest mesh's vertices (all used for training).
    #[arg(long, value_name = "ANIM")]
    pub frames: PathBuf,
    /// Held-out frames to measure (GLB: its animation's frames, else its targets; or an OBJ
    /// folder). Overrides the held-out frames taken from --frames.
    #[arg(long, value_name = "ANIM")]
    pub test_frames: Option<PathBuf>,
    /// Region file (JSON).
    #[arg(long, value_name = "R.json")]
    pub regions: PathBuf,
    /// Marker set: {"markers": [{"name": "...", "vertex": N}, ...]}.
    #[arg(long, value_name = "M.json")]
    pub markers: PathBuf,
    /// Rig written (JSON); its report goes beside it.
    #[arg(long, value_name = "RIG.json")]
    pub out: PathBuf,
    /// Method the rig uses by default in `fr animate`.
    #[arg(long, value_enum, default_value_t = MethodArg::Ridge)]
    pub method: MethodArg,
    /// No summary line.
    #[arg(long)]
    pub quiet: bool,
}

/// Arguments of `fr animate`.
#[derive(clap::Args, Debug, Clone)]
pub struct AnimateArgs {
    /// Rig from `fr train-markers`.
    #[arg(long, value_name = "RIG.json")]
    pub rig: PathBuf,
    /// Marker trajectories: CSV `frame,marker,x,y,z` in the rest mesh's frame.
    #[arg(long, value_name = "TRAJ.csv")]
    pub markers: PathBuf,
    /// Output GLB: the rest mesh with one morph target per frame and the animation.
    #[arg(long, value_name = "ANIM.glb")]
    pub out: PathBuf,
    /// Rest mesh (default: the one the rig was trained on).
    #[arg(long, value_name = "SRC")]
    pub rest: Option<PathBuf>,
    /// Method (default: the rig's).
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// Frames per second of the animation.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Also write every frame as OBJ into this folder.
    #[arg(long, value_name = "DIR")]
    pub obj_frames: Option<PathBuf>,
    /// No summary line.
    #[arg(long)]
    pub quiet: bool,
}

/// Arguments of `fr retarget`.
#[derive(clap::Args, Debug, Clone)]
pub struct RetargetArgs {
    /// The source (rest) mesh the animation is defined on.
    #[arg(long, value_name = "SRC")]
    pub src: PathBuf,
    /// The registered (fitted) model: the source's topology on the target (e.g.
    /// `fr register`'s registered.obj; its MTL texture is embedded in the output).
    #[arg(long, value_name = "FITTED")]
    pub registered: PathBuf,
    /// The animation: a GLB with morph targets (+ animation) on the source's vertices, or a
    /// folder of OBJ frames.
    #[arg(long, value_name = "ANIM")]
    pub anim: PathBuf,
    /// Output GLB: the fitted model with the retargeted morph targets and the animation.
    #[arg(long, value_name = "OUT.glb")]
    pub out: PathBuf,
    /// Displacement mapping.
    #[arg(long, value_enum, default_value_t = ScaleArg::Auto)]
    pub scale: ScaleArg,
    /// The registration's report (`fr register`'s report.json), for the prior fit's similarity;
    /// default: report.json beside FITTED, when there is one.
    #[arg(long, value_name = "REPORT.json")]
    pub registration: Option<PathBuf>,
    /// Also write every retargeted frame (or, for a GLB without animation, every target at
    /// weight 1) as OBJ into this folder.
    #[arg(long, value_name = "DIR")]
    pub obj_frames: Option<PathBuf>,
    /// Frames per second for an OBJ-folder animation.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// No summary line.
    #[arg(long)]
    pub quiet: bool,
}

fn bad(what: impl Into<String>, msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(Error::input(what, msg))
}

fn report_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    out.with_file_name(format!("{stem}.report.json"))
}

/// Refuses outputs that would overwrite an input, and an output in a missing folder's place.
fn check_outputs(outputs: &[&Path], inputs: &[&Path]) -> Result<()> {
    for o in outputs {
        if o.is_dir() {
            return Err(bad(o.display().to_string(), "is a folder, expected a file name"));
        }
        if let Some(i) = inputs.iter().find(|i| same_file(i, o)) {
            return Err(bad(o.display().to_string(), format!("would overwrite the input {}", i.display())));
        }
    }
    Ok(())
}

fn create_parent(p: &Path) -> Result<()> {
    if let Some(d) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create the folder {}", d.display()))?;
    }
    Ok(())
}

/// Frames read from a GLB or an OBJ folder: displacements from `rest`.
struct Frames {
    /// Names of the morph targets (GLB) or frame files.
    names: Vec<String>,
    /// Displacement per target / frame.
    fields: Vec<Vec<DVec3>>,
    /// The GLB's animation, if any.
    animation: Option<MorphAnimation>,
    /// True for an OBJ folder.
    folder: bool,
}

fn read_frames(path: &Path, rest: &Mesh, rest_name: &str) -> Result<Frames> {
    let limits = io::Limits::default();
    if path.is_dir() {
        let meshes = io::read_obj_frames(path, &limits)?;
        let names: Vec<String> = meshes.iter().map(|(n, _)| path.join(n).display().to_string()).collect();
        let ms: Vec<Mesh> = meshes.into_iter().map(|(_, m)| m).collect();
        let fields = animation::displacements_from_meshes(rest, &ms, &names, rest_name)?;
        Ok(Frames { names, fields, animation: None, folder: true })
    } else {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        if ext != "glb" && ext != "gltf" {
            if !path.exists() {
                return Err(anyhow::Error::new(Error::io(path, std::io::Error::from(std::io::ErrorKind::NotFound))));
            }
            return Err(bad(path.display().to_string(), "expected a .glb/.gltf file with morph targets or a folder of .obj frames"));
        }
        let ms = io::read_glb_morph_targets(path, &limits)?;
        let names: Vec<String> = ms.names.iter().map(|n| format!("{}: morph target {n:?}", path.display())).collect();
        animation::check_frames(&ms.deltas, &names, rest.positions.len(), rest_name)?;
        Ok(Frames { names: ms.names, fields: ms.deltas, animation: ms.animation, folder: false })
    }
}

fn texture_of(mesh: &Mesh) -> Result<Option<Vec<u8>>> {
    Ok(io::read_texture_png(mesh.texture.as_ref(), &io::Limits::default())?)
}

fn one_hot_animation(frames: usize, fps: f64, name: &str) -> MorphAnimation {
    MorphAnimation {
        name: name.to_string(),
        times: (0..frames).map(|i| i as f64 / fps).collect(),
        weights: (0..frames).map(|i| (0..frames).map(|j| if i == j { 1.0 } else { 0.0 }).collect()).collect(),
    }
}

fn write_obj_frames(dir: &Path, mesh: &Mesh, fields: &[Vec<DVec3>]) -> Result<Vec<String>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create the folder {}", dir.display()))?;
    let material = match &mesh.texture {
        Some(fr_core::TextureRef::File(p)) if p.is_file() => {
            let abs = std::fs::canonicalize(p).unwrap_or_else(|_| p.clone());
            Some(io::ObjMaterial { name: "fitted".into(), texture_file: Some(abs.display().to_string()) })
        }
        _ => None,
    };
    let mut names = Vec::new();
    for (i, f) in fields.iter().enumerate() {
        let pos: Vec<DVec3> = mesh.positions.iter().zip(f).map(|(p, d)| *p + *d).collect();
        let name = format!("frame_{i:04}.obj");
        io::write_obj(dir.join(&name), &mesh.with_positions(pos), material.as_ref())?;
        names.push(name);
    }
    Ok(names)
}

fn check_fps(fps: f64) -> Result<()> {
    if !(fps > 0.0 && fps.is_finite()) {
        return Err(bad("--fps", format!("must be a positive number, got {fps}")));
    }
    Ok(())
}

#[derive(Serialize)]
struct TrainReport<'a> {
    #[serde(flatten)]
    run: Run,
    rest: String,
    frames: String,
    regions_file: String,
    markers_file: String,
    output: String,
    vertices: usize,
    regions: Vec<animation::RegionReport>,
    training: &'a animation::TrainingReport,
    default_method: Method,
    read_seconds: f64,
    total_seconds: f64,
}

/// Runs `fr train-markers`.
pub fn train(args: &TrainArgs, started: Instant) -> Result<()> {
    let rp = report_path(&args.out);
    let mut inputs: Vec<&Path> = vec![&args.rest, &args.frames, &args.regions, &args.markers];
    if let Some(t) = &args.test_frames {
        inputs.push(t);
    }
    check_outputs(&[&args.out, &rp], &inputs)?;
    let t_read = Instant::now();
    let rest_name = args.rest.display().to_string();
    let rest = io::read_mesh(&args.rest, &io::Limits::default())?;
    let region_file = io::read_regions(&args.regions)?;
    let markers = io::read_markers(&args.markers)?;
    io::check_markers(&markers, &rest, &args.markers.display().to_string())?;
    let regions = RegionSet::new(&rest, &region_file, &args.regions.display().to_string())?;
    let frames = read_frames(&args.frames, &rest, &rest_name)?;
    let mut test = Vec::new();
    if let Some(t) = &args.test_frames {
        let tf = read_frames(t, &rest, &rest_name)?;
        test = match &tf.animation {
            Some(a) => animation::animation_displacements(&tf.fields, a)?,
            None => tf.fields,
        };
    } else if let Some(a) = &frames.animation {
        test = animation::animation_displacements(&frames.fields, a)?;
    }
    let read_seconds = t_read.elapsed().as_secs_f64();
    // Morph targets are exchangeable poses; a folder of OBJ frames is a clip (contiguous folds).
    let fold_layout = if args.frames.is_dir() { FoldLayout::Blocks } else { FoldLayout::Interleaved };
    let params = TrainParams { default_method: args.method.into(), fold_layout, ..Default::default() };
    let rest_abs = std::fs::canonicalize(&args.rest).unwrap_or_else(|_| args.rest.clone());
    let rig = animation::train(&rest, &rest_abs.display().to_string(), &regions, &markers, &frames.fields, &test, &params)?;
    create_parent(&args.out)?;
    io::write_json(&args.out, &rig)?;
    let report = TrainReport {
        run: Run::new("train-markers"),
        rest: rest_name,
        frames: args.frames.display().to_string(),
        regions_file: args.regions.display().to_string(),
        markers_file: args.markers.display().to_string(),
        output: args.out.display().to_string(),
        vertices: rest.positions.len(),
        regions: regions.report(),
        training: &rig.training,
        default_method: rig.default_method,
        read_seconds,
        total_seconds: started.elapsed().as_secs_f64(),
    };
    io::write_json(&rp, &report)?;
    if !args.quiet {
        let t = &rig.training;
        let pct = |e: Option<animation::FaceError>| e.map_or("n/a".to_string(), |e| format!("{:.1} %", 100.0 * e.relative));
        eprintln!(
            "fr: trained a rig of {} markers over {} regions ({} boundary vertices) on {} frames; held-out error ({} frames, relative to the mean displacement): seed {}, ridge {} (λ {:e}), MVC floor {}; {}",
            t.markers,
            regions.regions.len(),
            t.boundary_vertices,
            t.train_frames,
            t.test_frames,
            pct(t.seed_test),
            pct(t.ridge_test),
            t.ridge_lambda_rel,
            pct(t.mvc_floor_test),
            args.out.display()
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct AnimateReport {
    #[serde(flatten)]
    run: Run,
    rig: String,
    rest: String,
    markers_file: String,
    output: String,
    method: Method,
    frames: usize,
    markers: usize,
    vertices: usize,
    fps: f64,
    textured: bool,
    obj_frames: Vec<String>,
    max_displacement: f64,
    read_seconds: f64,
    animate_seconds: f64,
    write_seconds: f64,
    total_seconds: f64,
}

/// Runs `fr animate`.
pub fn animate(args: &AnimateArgs, started: Instant) -> Result<()> {
    check_fps(args.fps)?;
    let rp = report_path(&args.out);
    check_outputs(&[&args.out, &rp], &[&args.rig, &args.markers])?;
    let t_read = Instant::now();
    let rig: animation::Rig = io::read_json(&args.rig)?;
    let rest_path = args.rest.clone().unwrap_or_else(|| PathBuf::from(&rig.rest_mesh));
    let rest = io::read_mesh(&rest_path, &io::Limits::default()).with_context(|| format!("rest mesh of the rig {}", args.rig.display()))?;
    let anim = Animator::from_rig(&rig, &rest, &args.rig.display().to_string())?;
    let traj = io::read_marker_csv(&args.markers)?;
    let md = anim.marker_displacements(&traj.markers, &traj.positions, &args.markers.display().to_string())?;
    let texture = if rest.uv.is_some() { texture_of(&rest)? } else { None };
    let read_seconds = t_read.elapsed().as_secs_f64();
    let method: Method = args.method.map(Into::into).unwrap_or(anim.default_method);
    let t_anim = Instant::now();
    let fields = anim.displacements(&md, method);
    let animate_seconds = t_anim.elapsed().as_secs_f64();
    let t_write = Instant::now();
    create_parent(&args.out)?;
    let targets: Vec<(String, Vec<DVec3>)> = fields.iter().zip(&traj.frames).map(|(f, n)| (format!("frame_{n}"), f.clone())).collect();
    let options = GlbOptions {
        texture_png: texture.clone(),
        morph_targets: targets,
        animation: Some(one_hot_animation(fields.len(), args.fps, "markers")),
        name: Some("animated".into()),
        ..Default::default()
    };
    io::write_glb(&args.out, &rest, &options)?;
    let obj_frames = match &args.obj_frames {
        Some(d) => write_obj_frames(d, &rest, &fields)?,
        None => Vec::new(),
    };
    let write_seconds = t_write.elapsed().as_secs_f64();
    let report = AnimateReport {
        run: Run::new("animate"),
        rig: args.rig.display().to_string(),
        rest: rest_path.display().to_string(),
        markers_file: args.markers.display().to_string(),
        output: args.out.display().to_string(),
        method,
        frames: fields.len(),
        markers: anim.marker_names.len(),
        vertices: rest.positions.len(),
        fps: args.fps,
        textured: texture.is_some(),
        obj_frames,
        max_displacement: fields.iter().flatten().map(|d| d.length()).fold(0.0, f64::max),
        read_seconds,
        animate_seconds,
        write_seconds,
        total_seconds: started.elapsed().as_secs_f64(),
    };
    io::write_json(&rp, &report)?;
    if !args.quiet {
        eprintln!(
            "fr: animated {} frames from {} markers ({:?}) in {:.3} s; {}",
            fields.len(),
            anim.marker_names.len(),
            method,
            animate_seconds,
            args.out.display()
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct RetargetCliReport<'a> {
    #[serde(flatten)]
    run: Run,
    src: String,
    registered: String,
    anim: String,
    output: String,
    morph_targets: usize,
    animation_frames: usize,
    per_frame_targets: bool,
    textured: bool,
    obj_frames: Vec<String>,
    retarget: &'a animation::RetargetReport,
    scaling: &'a io::RetargetScaling,
    read_seconds: f64,
    write_seconds: f64,
    total_seconds: f64,
}

/// Runs `fr retarget`.
pub fn retarget(args: &RetargetArgs, started: Instant) -> Result<()> {
    check_fps(args.fps)?;
    let rp = report_path(&args.out);
    let requested = match args.scale {
        ScaleArg::None => Some(ScaleMode::None),
        ScaleArg::Jacobian => Some(ScaleMode::Jacobian),
        ScaleArg::Prior => Some(ScaleMode::Prior),
        ScaleArg::Auto => None,
    };
    let report_source = match &args.registration {
        Some(p) => io::ReportSource::Named(p),
        None => io::ReportSource::Beside(&args.registered),
    };
    let mut inputs = vec![args.src.as_path(), args.registered.as_path(), args.anim.as_path()];
    inputs.extend(args.registration.as_deref());
    // The report the scaling reads (the one beside FITTED too) is an input.
    let report_file = report_source.file(requested);
    inputs.extend(report_file.as_deref());
    check_outputs(&[&args.out, &rp], &inputs)?;
    let t_read = Instant::now();
    let limits = io::Limits::default();
    let src = io::read_mesh(&args.src, &limits)?;
    let fitted = io::read_mesh(&args.registered, &limits)?;
    if fitted.positions.len() != src.positions.len() || fitted.triangles != src.triangles {
        return Err(bad(
            args.registered.display().to_string(),
            format!(
                "is not the source registered: {} vertices / {} triangles, the source {} has {} / {} (same topology needed)",
                fitted.positions.len(),
                fitted.triangles.len(),
                args.src.display(),
                src.positions.len(),
                src.triangles.len()
            ),
        ));
    }
    let frames = read_frames(&args.anim, &src, &args.src.display().to_string())?;
    // Same topology: a fitted model without UVs (e.g. a PLY) takes the source's.
    let mut fitted = fitted;
    if fitted.uv.is_none() {
        fitted.uv = src.uv.clone();
    }
    let texture = if fitted.uv.is_some() { texture_of(&fitted)? } else { None };
    let read_seconds = t_read.elapsed().as_secs_f64();
    let scaling = io::retarget_scaling(requested, report_source, src.positions.len())?;
    let params = RetargetParams { scale: scaling.mode, prior_pose: scaling.prior_pose, ..Default::default() };
    let (fields, rreport) = animation::retarget(&src, &fitted, &frames.fields, &params)?;
    let t_write = Instant::now();
    create_parent(&args.out)?;
    let (targets, anim) = if frames.folder {
        let names: Vec<String> = (0..fields.len()).map(|i| format!("frame_{i:04}")).collect();
        (names.into_iter().zip(fields.iter().cloned()).collect::<Vec<_>>(), Some(one_hot_animation(fields.len(), args.fps, "frames")))
    } else {
        (frames.names.iter().cloned().zip(fields.iter().cloned()).collect(), frames.animation.clone())
    };
    let options =
        GlbOptions { texture_png: texture.clone(), morph_targets: targets, animation: anim.clone(), name: Some("retargeted".into()), ..Default::default() };
    io::write_glb(&args.out, &fitted, &options)?;
    let obj_frames = match &args.obj_frames {
        Some(d) => {
            let per_frame = match (&anim, frames.folder) {
                (Some(a), false) => animation::animation_displacements(&fields, a)?,
                _ => fields.clone(),
            };
            write_obj_frames(d, &fitted, &per_frame)?
        }
        None => Vec::new(),
    };
    let write_seconds = t_write.elapsed().as_secs_f64();
    let report = RetargetCliReport {
        run: Run::new("retarget"),
        src: args.src.display().to_string(),
        registered: args.registered.display().to_string(),
        anim: args.anim.display().to_string(),
        output: args.out.display().to_string(),
        morph_targets: fields.len(),
        animation_frames: anim.as_ref().map_or(0, |a| a.times.len()),
        per_frame_targets: frames.folder,
        textured: texture.is_some(),
        obj_frames,
        retarget: &rreport,
        scaling: &scaling,
        read_seconds,
        write_seconds,
        total_seconds: started.elapsed().as_secs_f64(),
    };
    io::write_json(&rp, &report)?;
    if !args.quiet {
        eprintln!(
            "fr: retargeted {} {} onto {} ({:?} scaling, mean local scale {:.3}); {}",
            fields.len(),
            if frames.folder { "frames" } else { "morph targets" },
            args.registered.display(),
            params.scale,
            rreport.jacobian_scale_mean,
            args.out.display()
        );
        if let Some(note) = &scaling.note {
            eprintln!("fr: note: jacobian scaling, not the prior fit's: {note}");
        }
    }
    Ok(())
}
