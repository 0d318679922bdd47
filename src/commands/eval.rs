//! `rig eval --mesh REC --dataset DIR`: a reconstructed mesh against the ground truth by the
//! evaluation protocol (Chamfer, F-score at τ and at 0.5/1/2 mm, normal error; see
//! [`reconstruction::eval`]). The JSON goes to stdout (and `--json OUT`), a human summary to stderr.

use anyhow::{Context, Result, bail};
use clap::Args;
use formats::mesh::TriangleMesh;
use reconstruction::eval::{EvalOptions, STANDARD_TAUS_MM, evaluate};
use reconstruction::files::write_atomically;
use reconstruction::mesh::views::{ground_truth_mesh_path, load_masked_views};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `rig eval`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig eval --mesh scans/spot/T/recon/mesh.ply --dataset scans/spot/T
  rig eval --mesh hull.ply --gt scans/spot/T/gt/mesh.ply --dataset scans/spot/T --tau 1 --json eval.json
  rig eval --mesh rec.ply --dataset DiLiGenT-MV/mvpmsData/bearPNG --stride 2")]
pub struct EvalArgs {
    /// The reconstructed mesh (PLY or OBJ), in the dataset's world frame (a scan's turntable
    /// frame, or a DiLiGenT-MV object's own frame).
    #[arg(long)]
    pub mesh: PathBuf,
    /// The ground-truth mesh; by default the dataset's own (a scan's gt/mesh.ply, a DiLiGenT-MV
    /// object's mesh_Gt.ply).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// The views whose in-mask pixels cast the rays: a scan-store folder (masks from
    /// gt/vNNN/mask.png when present, else computed from the frames) or a DiLiGenT-MV object
    /// folder.
    #[arg(long)]
    pub dataset: PathBuf,
    /// F-score threshold, mm (0.5, 1 and 2 mm are always reported too).
    #[arg(long, default_value_t = 0.5)]
    pub tau: f64,
    /// Cast a ray through every K-th pixel along x and y only (faster, fewer points).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Also write the JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Runs `rig eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    let started = Instant::now();
    let gt_path = match &args.gt {
        Some(path) => path.clone(),
        None => match ground_truth_mesh_path(&args.dataset)? {
            Some(path) => path,
            None => bail!(
                "{} has no ground-truth mesh (gt/mesh.ply or mesh_Gt.ply): pass --gt",
                args.dataset.display()
            ),
        },
    };
    let reconstructed = TriangleMesh::load(&args.mesh)?;
    let ground_truth = TriangleMesh::load(&gt_path)?;
    let views = load_masked_views(&args.dataset)?;
    let mut taus_mm = vec![args.tau];
    taus_mm.extend(STANDARD_TAUS_MM);
    let options = EvalOptions {
        stride: args.stride,
        taus_mm,
    };
    let evaluation =
        evaluate(&reconstructed, &ground_truth, &views, &options).with_context(|| {
            format!(
                "evaluating {} against {} through the views of {}",
                args.mesh.display(),
                gt_path.display(),
                args.dataset.display()
            )
        })?;
    let mut json = evaluation.to_json();
    if let Some(object) = json.as_object_mut() {
        object.insert("mesh".into(), args.mesh.display().to_string().into());
        object.insert("ground_truth".into(), gt_path.display().to_string().into());
        object.insert("dataset".into(), args.dataset.display().to_string().into());
        object.insert("tau_mm".into(), args.tau.into());
    }
    let text = serde_json::to_string_pretty(&json)?;
    println!("{text}");
    if let Some(out) = &args.json {
        write_atomically(out, format!("{text}\n").as_bytes())?;
    }
    let (rec_points, gt_points) = evaluation.point_counts();
    eprintln!(
        "{}: Chamfer {:.3} mm (accuracy {:.3}, completeness {:.3}) over {rec_points} + {gt_points} ray hits in {} views",
        args.mesh.display(),
        evaluation.chamfer_mm,
        evaluation.accuracy_mm,
        evaluation.completeness_mm,
        views.len()
    );
    for f in &evaluation.fscores {
        eprintln!(
            "  F-score @ {} mm: {:.3} (precision {:.3}, recall {:.3})",
            f.tau_mm, f.fscore, f.precision, f.recall
        );
    }
    match evaluation.normal_error_deg {
        Some(e) => eprintln!("  normal error: {e:.2}° mean over pixels hitting both meshes"),
        None => eprintln!("  normal error: no pixel hits both meshes"),
    }
    eprintln!("  {:.2} s", started.elapsed().as_secs_f64());
    Ok(())
}
