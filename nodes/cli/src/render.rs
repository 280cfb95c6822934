//! `incise render`: the deformed surface (per-tissue colours) and the tool, offscreen to PNG, from
//! a bag's recorded surfaces and poses or from a scene simulated for a while.

use anyhow::{bail, Context, Result};
use clap::Args;
use incise_fem::tool::{Pose, Tool};
use incise_gpu::collision::{apply, CollisionChoice};
use incise_gpu::render::{label_color, shape_triangles, Camera, Renderer, Triangle, TOOL_COLOR};
use incise_msgs::shm::{Surface, ToolPose};
use incise_recorder::{cdr, read};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct RenderArgs {
    /// A bag (.mcap, or a rosbag2 folder) with `/incise/sim/surface`, or a scene (built-in name
    /// or TOML).
    pub input: String,
    /// Bag: the time to show, s from its start (default: its end). Scene: seconds simulated
    /// first (default 0: the rest state), tool away.
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub at: Option<f64>,
    /// This many frames evenly over the bag (or over --at of a scene), into the folder -o names
    /// (frame-0000.png …).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub frames: Option<u32>,
    /// The PNG to write (a folder with --frames).
    #[arg(short, long)]
    pub output: PathBuf,
    #[arg(long, default_value_t = 1280, value_parser = clap::value_parser!(u32).range(1..=16_384))]
    pub width: u32,
    #[arg(long, default_value_t = 960, value_parser = clap::value_parser!(u32).range(1..=16_384))]
    pub height: u32,
    /// Camera azimuth and elevation, degrees (azimuth from +x about +z, z up as in ROS).
    #[arg(long, default_value = "-60,35", value_parser = parse_view, allow_hyphen_values = true)]
    pub view: (f64, f64),
    /// Leave the tool out.
    #[arg(long)]
    pub no_tool: bool,
    /// Scene input: the collision between parts while simulating.
    #[arg(long, value_parser = crate::fem::collision_parser(), default_value_t = CollisionChoice::Scene)]
    pub collision: CollisionChoice,
}

fn parse_view(s: &str) -> std::result::Result<(f64, f64), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("`{s}`: {e}"))?;
    match v[..] {
        [a, e] if a.is_finite() && (-90.0..=90.0).contains(&e) => Ok((a, e)),
        _ => Err(format!(
            "`{s}`: expected AZIMUTH,ELEVATION in degrees, elevation in [-90, 90]"
        )),
    }
}

/// One picture's content.
struct Frame {
    surface: Vec<Triangle>,
    /// Each tool's triangles.
    tool: Vec<Vec<Triangle>>,
    label: String,
}

pub fn render(a: RenderArgs) -> Result<()> {
    if let Some(at) = a.at {
        if !(at.is_finite() && at >= 0.0) {
            bail!("--at {at}: expected a time ≥ 0 s");
        }
    }
    if a.frames == Some(0) {
        bail!("--frames 0: expected at least one");
    }
    let path = Path::new(&a.input);
    let is_bag = path.is_dir() || path.extension().is_some_and(|e| e == "mcap");
    let frames = if is_bag {
        bag_frames(path, &a)?
    } else {
        scene_frames(&a)?
    };
    let gpu = incise_gpu::Gpu::new().context("incise render")?;
    let renderer = Renderer::new(&gpu);
    // one camera for every frame: the first frame's surface, so that a sequence does not jump
    let (lo, hi) = bounds(&frames[0].surface).context("nothing to draw: the surface is empty")?;
    let camera = Camera::framing(lo, hi, a.view.0, a.view.1);
    let centre = (lo + hi) * 0.5;
    let reach = (hi - lo).norm() * 1.5;
    if a.frames.is_some() {
        std::fs::create_dir_all(&a.output)
            .with_context(|| format!("{}: cannot create the folder", a.output.display()))?;
    }
    for (k, f) in frames.iter().enumerate() {
        let mut tris = f.surface.clone();
        // a tool far from the body (parked, or not yet in view) would shrink the body to a dot
        for tool in f.tool.iter().filter(|_| !a.no_tool) {
            if tool
                .iter()
                .all(|t| t.p.iter().all(|p| (p - centre).norm() < reach))
            {
                tris.extend(tool);
            }
        }
        let img = renderer.draw(&tris, &camera, a.width, a.height, [0.11, 0.12, 0.14])?;
        let out = if a.frames.is_some() {
            a.output.join(format!("frame-{k:04}.png"))
        } else {
            a.output.clone()
        };
        img.save_png(&out)?;
        println!(
            "{}: {} ({} triangles, {}×{}, {})",
            out.display(),
            f.label,
            f.surface.len(),
            a.width,
            a.height,
            renderer.adapter()
        );
    }
    Ok(())
}

fn bounds(tris: &[Triangle]) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let mut it = tris.iter().flat_map(|t| t.p);
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), p| (lo.inf(&p), hi.sup(&p))))
}

fn tool_triangles(tool: &Tool, pose: &Pose) -> Vec<Triangle> {
    shape_triangles(&tool.repulsion, pose, TOOL_COLOR)
}

/// The frames of a bag: the surface and tool pose last recorded at or before each time.
fn bag_frames(path: &Path, a: &RenderArgs) -> Result<Vec<Frame>> {
    let info = read::info(path)?;
    let surfaces = info
        .channels
        .iter()
        .find(|c| c.topic == "/incise/sim/surface")
        .map_or(0, |c| c.count);
    if surfaces == 0 {
        bail!(
            "{}: no /incise/sim/surface messages (record with `incise run --record`)",
            path.display()
        );
    }
    let (start, end) = (info.start_ns, info.end_ns);
    let span = (end - start) as f64 * 1e-9;
    let at = a.at.unwrap_or(span);
    if at > span + 1e-9 {
        bail!("--at {at} s: {} lasts {span:.3} s", path.display());
    }
    let n = a.frames.unwrap_or(1);
    let targets: Vec<u64> = (0..n)
        .map(|k| {
            let t = if n == 1 {
                at
            } else {
                at * k as f64 / (n - 1) as f64
            };
            start + (t * 1e9).round() as u64
        })
        .collect();
    // the scene named in the bag gives the tools' shapes
    let tools: Vec<Tool> = info
        .metadata
        .get("incise")
        .and_then(|m| m.get("scene"))
        .map(|s| match incise_fem::Scene::load(s) {
            Ok(sc) => sc.tools,
            Err(e) => {
                tracing::warn!("{}: the tools are not drawn: {e}", path.display());
                Vec::new()
            }
        })
        .unwrap_or_default();
    // the tool a pose drives: by id, or a one-tool scene's tool whatever the id (as the fem)
    let tool_of = |id: u32| -> Option<&Tool> {
        match tools.as_slice() {
            [one] => Some(one),
            all => all.iter().find(|t| t.id == id),
        }
    };
    let mut frames: Vec<Option<Frame>> = (0..n).map(|_| None).collect();
    // the newest pose of each device
    let (mut surface, mut poses): (Option<(u64, Surface)>, Vec<ToolPose>) = (None, Vec::new());
    let mut next = 0usize;
    let mut bad = None;
    let mut fill =
        |upto: u64, surface: &Option<(u64, Surface)>, poses: &[ToolPose], next: &mut usize| {
            while *next < targets.len() && targets[*next] < upto {
                if let Some((t, s)) = surface {
                    frames[*next] = Some(Frame {
                        surface: surface_triangles(s),
                        tool: poses
                            .iter()
                            .filter(|p| p.is_valid(1e3))
                            .filter_map(|p| {
                                tool_of(p.tool_id)
                                    .map(|t| tool_triangles(t, &incise_fem::node::pose_of(p)))
                            })
                            .collect(),
                        label: format!(
                            "t = {:.3} s (surface of fem step {} at {:.3} s)",
                            (targets[*next] - start) as f64 * 1e-9,
                            s.sim_step,
                            (t - start) as f64 * 1e-9
                        ),
                    });
                }
                *next += 1;
            }
        };
    read::read_messages(path, |m| {
        if bad.is_some() {
            return;
        }
        let topic = m.channel.topic.as_str();
        if topic != "/incise/sim/surface" && topic != "/incise/tool/pose" {
            return;
        }
        fill(m.log_ns, &surface, &poses, &mut next);
        let r = if topic == "/incise/sim/surface" {
            cdr::decode::<Surface>(m.data).map(|s| surface = Some((m.log_ns, s)))
        } else {
            cdr::decode::<ToolPose>(m.data).map(|p| {
                match poses.iter_mut().find(|q| q.tool_id == p.tool_id) {
                    Some(q) => *q = p,
                    None => poses.push(p),
                }
            })
        };
        if let Err(e) = r {
            bad = Some(format!(
                "{}: message {} on {topic}: {e}",
                path.display(),
                m.sequence
            ));
        }
    })?;
    if let Some(e) = bad {
        bail!(e);
    }
    fill(u64::MAX, &surface, &poses, &mut next);
    frames
        .into_iter()
        .enumerate()
        .map(|(k, f)| {
            f.with_context(|| {
                format!(
                    "{}: no surface recorded by {:.3} s",
                    path.display(),
                    (targets[k] - start) as f64 * 1e-9
                )
            })
        })
        .collect()
}

fn surface_triangles(s: &Surface) -> Vec<Triangle> {
    s.triangles
        .iter()
        .map(|t| Triangle {
            p: t.vertices
                .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)),
            color: label_color(t.label),
        })
        .collect()
}

/// The frames of a scene: its surface after each simulated time (tool away).
fn scene_frames(a: &RenderArgs) -> Result<Vec<Frame>> {
    let scene = incise_fem::scene::open(&a.input, None)?;
    let mut tissue = scene.tissue(&mut |_, _| {})?;
    if let Some(path) = apply(&mut tissue, &scene, a.collision)
        .with_context(|| format!("--collision {}", a.collision))?
    {
        eprintln!("collision between parts: {path}");
    }
    let dt = tissue.sim.params.dt;
    let at = a.at.unwrap_or(0.0);
    let n = a.frames.unwrap_or(1);
    let away = Pose::at(Vector3::repeat(1e9));
    let mut frames = Vec::new();
    let mut steps = 0u64;
    for k in 0..n {
        let t = if n == 1 {
            at
        } else {
            at * k as f64 / (n - 1) as f64
        };
        let target = (t / dt).round() as u64;
        while steps < target {
            tissue.step(away)?;
            steps += 1;
        }
        let labels = &scene.volume.labels;
        let surface = tissue
            .surface
            .triangles()
            .map(|tr| {
                let voxel = tissue.surface.vertices[tr[0] as usize].voxel;
                Triangle {
                    p: tr.map(|v| tissue.surface.positions[v as usize]),
                    color: label_color(labels[voxel as usize]),
                }
            })
            .collect();
        frames.push(Frame {
            surface,
            tool: Vec::new(),
            label: format!(
                "{} after {steps} steps ({:.3} s)",
                scene.source.display(),
                steps as f64 * dt
            ),
        });
    }
    Ok(frames)
}
