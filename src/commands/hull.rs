//! `rig hull DIR --out hull.ply`: the visual-hull baseline of a scan (or DiLiGenT-MV object):
//! carved from the silhouettes and poses, its surface on the silhouette boundaries, meshed
//! watertight (see [`reconstruction::mesh::hull`]). Written as binary PLY in the dataset's world frame
//! (and OBJ with `--obj`), ready for `rig eval`.

use anyhow::{Context, Result};
use clap::Args;
use reconstruction::mesh::views::load_masked_views;
use reconstruction::mesh::{MeshSummary, visual_hull_from_silhouettes};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `rig hull`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig hull scans/spot/T --out hull.ply
  rig hull scans/spot/T --out hull.ply --resolution 256 --obj
  rig eval --mesh hull.ply --dataset scans/spot/T      its Chamfer and F-score")]
pub struct HullArgs {
    /// A scan-store folder (masks from gt/vNNN/mask.png when present, else computed from the
    /// frames) or a DiLiGenT-MV object folder.
    pub dir: PathBuf,
    /// The mesh to write (binary PLY).
    #[arg(long, default_value = "hull.ply")]
    pub out: PathBuf,
    /// Grid cells along the longest side of the object's box.
    #[arg(long, default_value_t = 128)]
    pub resolution: usize,
    /// Also write an OBJ beside the PLY (same name, .obj).
    #[arg(long)]
    pub obj: bool,
}

/// Runs `rig hull`.
pub fn run(args: HullArgs) -> Result<()> {
    let started = Instant::now();
    let views = load_masked_views(&args.dir)?;
    let loaded_s = started.elapsed().as_secs_f64();
    let mesh = visual_hull_from_silhouettes(&views, args.resolution)
        .with_context(|| format!("carving the visual hull of {}", args.dir.display()))?;
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    mesh.write_ply(&args.out)?;
    if args.obj {
        mesh.write_obj(&args.out.with_extension("obj"))?;
    }
    let summary = MeshSummary::of(&mesh);
    println!(
        "visual hull of {} views at {} cells: {} vertices, {} triangles, {}watertight, area {:.0} mm², volume {:.0} mm³ -> {} ({loaded_s:.2} s loading, {:.2} s in all)",
        views.len(),
        args.resolution,
        summary.vertices,
        summary.triangles,
        if summary.watertight { "" } else { "NOT " },
        summary.area_mm2,
        summary.volume_mm3,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
