//! Subcommand implementations: thin wrappers that parse, call the libraries and print.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use domain::Pose;
use sim::{image, render as rendering, SceneStore};

#[derive(Args)]
pub struct RenderArgs {
    /// Scene name, e.g. FloorPlan26 or FloorPlan_Val2_3.
    #[arg(long)]
    pub scene: String,
    /// Pose as x,z,yaw,pitch; default: the free cell nearest the scene's centre, yaw 0, pitch 0.
    #[arg(long)]
    pub pose: Option<String>,
    /// Square resolution in pixels.
    #[arg(long, default_value_t = 256)]
    pub resolution: u32,
    #[arg(long)]
    pub out: PathBuf,
}

/// The free cell closest to the scene's centre.
pub fn default_pose(scene: &sim::Scene) -> Pose {
    let (cx, cz) = scene.world.spec.bounds.center();
    let grid = &scene.world.grid;
    let cell = (0..grid.cells.len() as u32)
        .min_by(|&a, &b| {
            let d = |c: u32| {
                let (x, z) = grid.position(c);
                (x - cx).powi(2) + (z - cz).powi(2)
            };
            d(a).total_cmp(&d(b))
        })
        .expect("scene has free cells");
    let (x, z) = grid.position(cell);
    Pose { x, z, yaw: 0, pitch: 0 }
}

pub fn render(a: RenderArgs) -> anyhow::Result<()> {
    if a.resolution == 0 || a.resolution > sim::MAX_RESOLUTION {
        bail!("--resolution must be in 1..={}", sim::MAX_RESOLUTION);
    }
    let store = SceneStore::new();
    let scene = store.get(&a.scene)?;
    let pose = match &a.pose {
        Some(p) => Pose::parse(p)?,
        None => default_pose(&scene),
    };
    scene.state(&pose)?;
    let frame = rendering::render(&scene.world, &scene.world.query(), &pose, a.resolution);
    image::write_png(&a.out, frame.width, frame.height, &frame.rgb).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {} ({}x{}) from {} at {pose}", a.out.display(), a.resolution, a.resolution, a.scene);
    Ok(())
}

#[derive(Args)]
pub struct MapArgs {
    #[arg(long)]
    pub scene: String,
    /// Output file; the extension (.svg or .png) picks the format.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn map(a: MapArgs) -> anyhow::Result<()> {
    let spec = sim::generate(&a.scene)?;
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let bytes = match ext.as_str() {
        "svg" => image::map_svg(&spec, &[]).into_bytes(),
        "png" => image::map_png(&spec, &[]),
        _ => bail!("--out must end in .svg or .png, got {}", a.out.display()),
    };
    std::fs::write(&a.out, bytes).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {}
pub fn eval(_a: EvalArgs) -> anyhow::Result<()> {
    bail!("not yet")
}
#[derive(Args)]
pub struct EpisodesArgs {}
pub fn episodes(_a: EpisodesArgs) -> anyhow::Result<()> {
    bail!("not yet")
}
#[derive(Args)]
pub struct ServeArgs {}
pub fn serve(_a: ServeArgs) -> anyhow::Result<()> {
    bail!("not yet")
}
