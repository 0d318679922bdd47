//! The priors of a reconstruction kept on disk (`recon/priors/cache.bin`), so that a rerun — a
//! reconstruction resumed after a crash, the same scan meshed again, an ablation with other
//! loss weights — does not spend minutes recomputing the PS and MVS priors it already has.
//!
//! The cache is keyed by everything the priors depend on: the prior settings, the downsampling,
//! the CNN's weights file, every view's camera and pose, and a hash of every image and mask.
//! A key that does not match, or a file that is truncated or unreadable, is a miss (the priors
//! are computed again and the cache rewritten); it is never an error, since the cache only
//! saves time.
//!
//! Layout (little-endian): the magic `MVPSPRI1`, the key's length (u64) and its UTF-8 text, the
//! view count (u64), then per view its pixel count (u64) and the six per-pixel arrays of
//! [`ViewPriors`] in field order (normals as 3 × f32, booleans as one byte).

use super::data::{PriorOptions, PsPrior, ReconView, ViewPriors};
use crate::priors::cnn::committed_weights_path;
use anyhow::{Context, Result, bail};
use std::hash::{Hash, Hasher};
use std::path::Path;

const MAGIC: &[u8; 8] = b"MVPSPRI1";

/// What the priors compute, beyond the settings in the key: raised whenever a prior's
/// algorithm changes its output within one software version, so no cache of the old output is
/// reused. 2: the MVS confidence is the wide sweep's mass near the reported depth. 3: a PS
/// normal is confident only where its diffuse shading accounts for the pixel's light. 4: a CNN
/// normal is confident only where the robust fit's normal agrees with it, and is blended with it
/// there. 5: the CNN prior takes the robust fit's normal where the fit's shading explains the
/// pixel and the two are apart (`cnn::takes_fit_normal`). 6: the CNN is told the robust fit
/// (`cnn::fit_features`) and no longer averaged with it by default.
const PRIORS_REVISION: u32 = 6;

/// The text that identifies one set of priors: settings, software version, CNN weights file,
/// cameras, poses and a hash of the pixels.
pub fn cache_key(views: &[ReconView], options: &PriorOptions, downsample: u32) -> String {
    let mut pixels = std::collections::hash_map::DefaultHasher::new();
    for view in views {
        view.stack.width.hash(&mut pixels);
        view.stack.height.hash(&mut pixels);
        for image in &view.stack.images {
            for value in image {
                value.to_bits().hash(&mut pixels);
            }
        }
        for light in &view.stack.lights {
            for c in light.iter() {
                c.to_bits().hash(&mut pixels);
            }
        }
        view.stack.mask.hash(&mut pixels);
    }
    let cameras: Vec<String> = views
        .iter()
        .map(|v| format!("{:?} {:?}", v.camera, v.camera_from_world))
        .collect();
    // The CNN's weights file may change between builds of one version: its size and
    // modification time stand for its content (a touched file only costs a recomputation).
    let weights = match options.ps {
        PsPrior::Cnn => std::fs::metadata(committed_weights_path())
            .map(|m| format!("{} bytes, modified {:?}", m.len(), m.modified().ok()))
            .unwrap_or_else(|_| "absent".into()),
        _ => "unused".into(),
    };
    format!(
        "mvps-rig {} (priors revision {PRIORS_REVISION}); downsample {downsample}; {options:?}; \
         CNN weights {weights}; views {}; pixels {:016x}; cameras {}",
        env!("CARGO_PKG_VERSION"),
        views.len(),
        pixels.finish(),
        cameras.join(" | ")
    )
}

/// Writes the priors under `key` (atomically: a crash leaves the old file or none).
pub fn save(path: &Path, key: &str, priors: &[ViewPriors]) -> Result<()> {
    let mut bytes = Vec::new();
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&(key.len() as u64).to_le_bytes());
    bytes.extend_from_slice(key.as_bytes());
    bytes.extend_from_slice(&(priors.len() as u64).to_le_bytes());
    for view in priors {
        let n = view.ps_normals.len();
        if [
            view.ps_variance.len(),
            view.ps_confident.len(),
            view.depth_mm.len(),
            view.mvs_confidence.len(),
            view.mvs_confident.len(),
        ]
        .iter()
        .any(|&len| len != n)
        {
            bail!("a view's prior maps differ in size; not caching them");
        }
        bytes.extend_from_slice(&(n as u64).to_le_bytes());
        for normal in &view.ps_normals {
            for c in normal {
                bytes.extend_from_slice(&c.to_le_bytes());
            }
        }
        put_floats(&mut bytes, &view.ps_variance);
        bytes.extend(view.ps_confident.iter().map(|&b| b as u8));
        put_floats(&mut bytes, &view.depth_mm);
        put_floats(&mut bytes, &view.mvs_confidence);
        bytes.extend(view.mvs_confident.iter().map(|&b| b as u8));
    }
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    crate::files::write_atomically(path, &bytes)
}

/// The priors stored under `key` for views of these sizes, or `None` when the file is absent,
/// unreadable, for another key or for other image sizes.
pub fn load(path: &Path, key: &str, views: &[ReconView]) -> Option<Vec<ViewPriors>> {
    let bytes = std::fs::read(path).ok()?;
    let mut reader = Reader { bytes: &bytes };
    if reader.take(8)? != MAGIC {
        return None;
    }
    let key_len = reader.u64()? as usize;
    if reader.take(key_len)? != key.as_bytes() {
        return None;
    }
    if reader.u64()? as usize != views.len() {
        return None;
    }
    let mut priors = Vec::with_capacity(views.len());
    for view in views {
        let n = reader.u64()? as usize;
        if n != view.stack.pixel_count() {
            return None;
        }
        let normals = reader.floats(3 * n)?;
        priors.push(ViewPriors {
            ps_normals: normals
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
            ps_variance: reader.floats(n)?,
            ps_confident: reader.flags(n)?,
            depth_mm: reader.floats(n)?,
            mvs_confidence: reader.floats(n)?,
            mvs_confident: reader.flags(n)?,
        });
    }
    reader.bytes.is_empty().then_some(priors)
}

fn put_floats(bytes: &mut Vec<u8>, values: &[f32]) {
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
}

/// A cursor over the file's bytes; every read is `None` past the end.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.bytes.len() {
            return None;
        }
        let (head, tail) = self.bytes.split_at(n);
        self.bytes = tail;
        Some(head)
    }

    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }

    fn floats(&mut self, n: usize) -> Option<Vec<f32>> {
        let raw = self.take(n.checked_mul(4)?)?;
        Some(
            raw.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }

    fn flags(&mut self, n: usize) -> Option<Vec<bool>> {
        Some(self.take(n)?.iter().map(|&b| b != 0).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::priors::preprocess::PsStack;
    use calibration::camera::CameraModel;
    use nalgebra::{Isometry3, Vector3};

    fn view(width: u32, height: u32, value: f32) -> ReconView {
        let n = (width * height) as usize;
        ReconView {
            camera: CameraModel::pinhole(width, height, 0.8),
            camera_from_world: Isometry3::identity(),
            stack: PsStack {
                width,
                height,
                images: vec![vec![value; n]; 3],
                lights: vec![Vector3::z(); 3],
                mask: vec![true; n],
                geometry: None,
            },
        }
    }

    fn priors(n: usize) -> ViewPriors {
        ViewPriors {
            ps_normals: (0..n).map(|i| [i as f32, 0.5, -1.0]).collect(),
            ps_variance: (0..n).map(|i| i as f32 * 0.01).collect(),
            ps_confident: (0..n).map(|i| i % 2 == 0).collect(),
            depth_mm: (0..n).map(|i| 300.0 + i as f32).collect(),
            mvs_confidence: (0..n).map(|i| 1.0 / (1 + i) as f32).collect(),
            mvs_confident: (0..n).map(|i| i % 3 == 0).collect(),
        }
    }

    #[test]
    fn priors_come_back_only_for_the_same_key_and_sizes() {
        let dir = std::env::temp_dir().join(format!("rig-prior-cache-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("priors/cache.bin");
        let views = vec![view(4, 3, 0.5), view(4, 3, 0.25)];
        let options = PriorOptions {
            ps: PsPrior::Robust,
            cnn: crate::priors::cnn::CnnOptions::default(),
            compute: crate::priors::cnn::ComputeDevice::Cpu,
            mvs: crate::priors::mvs::MvsOptions::default(),
            mvs_image: crate::priors::mvs::MvsImage::Albedo,
            skip_mvs: false,
            skip_ps: false,
            use_uncertainty: true,
        };
        let key = cache_key(&views, &options, 1);
        let stored = vec![priors(12), priors(12)];
        save(&path, &key, &stored).unwrap();

        let back = load(&path, &key, &views).expect("the same key reads back");
        assert_eq!(back.len(), 2);
        for (a, b) in back.iter().zip(&stored) {
            assert_eq!(a.ps_normals, b.ps_normals);
            assert_eq!(a.ps_variance, b.ps_variance);
            assert_eq!(a.ps_confident, b.ps_confident);
            assert_eq!(a.depth_mm, b.depth_mm);
            assert_eq!(a.mvs_confidence, b.mvs_confidence);
            assert_eq!(a.mvs_confident, b.mvs_confident);
        }

        // One changed pixel, another downsampling or other settings give another key.
        let mut changed = views.clone();
        changed[1].stack.images[2][7] = 0.3;
        assert_ne!(cache_key(&changed, &options, 1), key);
        assert_ne!(cache_key(&views, &options, 2), key);
        let mut other = options.clone();
        other.skip_mvs = !other.skip_mvs;
        assert_ne!(cache_key(&views, &other, 1), key);
        assert!(load(&path, &cache_key(&changed, &options, 1), &changed).is_none());

        // A truncated file is a miss, not an error.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
        assert!(load(&path, &key, &views).is_none());
        assert!(load(&dir.join("absent.bin"), &key, &views).is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
