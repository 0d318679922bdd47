//! The fitted field's zero level set as a mesh in world millimetres: a coarse pass finds the
//! object's box, the fine grid is evaluated on the device in batches, marching cubes extracts
//! the surface and the largest connected component is kept (floaters dropped).

use super::data::Normalisation;
use super::field::SceneField;
use super::optimise::evaluate_sdf;
use crate::mesh::{MeshSummary, largest_component, marching_cubes, sample_grid};
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use formats::mesh::TriangleMesh;
use nalgebra::{Point3, Vector3};
use std::path::Path;

/// Signed distances in mm at world points.
fn field_mm(
    field: &SceneField,
    norm: &Normalisation,
    points: &[[f32; 3]],
    device: &Device,
) -> Result<Vec<f32>> {
    let centre = norm.centre;
    let scale = 1.0 / norm.radius;
    let flat: Vec<f32> = points
        .iter()
        .flat_map(|p| {
            [
                ((p[0] as f64 - centre[0]) * scale) as f32,
                ((p[1] as f64 - centre[1]) * scale) as f32,
                ((p[2] as f64 - centre[2]) * scale) as f32,
            ]
        })
        .collect();
    let f = evaluate_sdf(field, &flat, usize::MAX, device)?;
    Ok(f.iter().map(|v| v * norm.radius as f32).collect())
}

/// The mesh of the field's zero level set with `resolution` cells along the object's longest
/// side.
pub fn extract(
    field: &SceneField,
    norm: &Normalisation,
    resolution: usize,
    device: &Device,
) -> Result<TriangleMesh> {
    if resolution < 8 {
        bail!("a mesh resolution of {resolution} cells is too coarse (at least 8)");
    }
    let r = norm.radius;
    let centre = Point3::from(norm.centre);
    let (sphere_min, sphere_max) = (centre - Vector3::repeat(r), centre + Vector3::repeat(r));
    // Coarse pass: the box of the inside cells, padded by two coarse cells.
    // Points per device call: one readback each (see `transfer::evaluation_batch`).
    let batch = super::transfer::evaluation_batch(device);
    let coarse = sample_grid(sphere_min, sphere_max, 64, batch, |p| {
        field_mm(field, norm, p, device)
    })?;
    let [nx, ny, nz] = coarse.dims;
    let (mut min, mut max) = (
        Point3::new(f64::MAX, f64::MAX, f64::MAX),
        Point3::new(f64::MIN, f64::MIN, f64::MIN),
    );
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                if coarse.value(x, y, z) < 0.0 {
                    let p = coarse.point(x, y, z);
                    min = min.inf(&p);
                    max = max.sup(&p);
                }
            }
        }
    }
    if min.x > max.x {
        bail!(
            "the fitted field has no inside: the optimisation did not converge to a surface \
             (look at the loss curve in metrics.json)"
        );
    }
    let pad = Vector3::repeat(2.0 * 2.0 * r / 64.0);
    let (min, max) = ((min - pad).sup(&sphere_min), (max + pad).inf(&sphere_max));
    let grid = sample_grid(min, max, resolution, batch, |p| {
        field_mm(field, norm, p, device)
    })?;
    let mesh = largest_component(&marching_cubes(&grid, 0.0));
    if mesh.triangles.is_empty() {
        bail!("the fitted field's zero level set is empty at {resolution} cells");
    }
    Ok(mesh)
}

/// Writes the mesh as binary PLY at `path` and as OBJ beside it.
pub fn write(mesh: &TriangleMesh, path: &Path) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    crate::files::write_atomically(path, &mesh.to_ply_binary())?;
    let obj = path.with_extension("obj");
    mesh.write_obj(&obj)
        .with_context(|| format!("writing {}", obj.display()))
}

/// The `mesh` block of `metrics.json`.
pub fn summary(mesh: &TriangleMesh) -> serde_json::Value {
    serde_json::to_value(MeshSummary::of(mesh)).unwrap_or(serde_json::Value::Null)
}
