//! Argument types several commands share: `rig scan`'s (which `rig queue add scan` takes
//! whole) with their conversion into a [`ScanRequest`], `rig reconstruct`'s (which `rig queue`
//! checks a queued reconstruction's arguments against when it is added), and the
//! reconstruction's choices as the command line spells them. The libraries beneath know nothing of clap: the commands
//! take these and convert them into the libraries' typed options.

use crate::scan::{
    HardwareRequest, PlanOverrides, RigRequest, SIM_TARGETS, ScanRequest, SimulatedRigRequest,
    parse_resolution,
};
use crate::store::check_name;
use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use reconstruction::priors::cnn::{
    ComputeDevice, DEFAULT_MAX_DISAGREEMENT_DEG, DEFAULT_MC_SAMPLES, DEFAULT_ROTATIONS, DEFAULT_TAU,
};
use reconstruction::priors::mvs::{MvsDevice, MvsImage, MvsOptions};
use reconstruction::recon::data::PsPrior;
use reconstruction::recon::pipeline::FieldConfig;
use std::path::{Path, PathBuf};

/// Arguments of `rig scan`.
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// What is on the turntable; names the scan folder (STORE/OBJECT/TIMESTAMP): letters,
    /// digits, `-`, `_` and `.` (not first).
    #[arg(long, required_unless_present = "resume", value_parser = parse_object_name)]
    pub object: Option<String>,
    /// Scan profile from rig.toml, or a built-in one (default, quick).
    #[arg(long, default_value = "default", value_parser = parse_profile_name)]
    pub profile: String,
    /// Use the simulated rig (controller firmware on a pty, rendering camera).
    #[arg(long)]
    pub sim: bool,
    /// With --sim: the object, an OBJ/PLY file or `demo`.
    #[arg(long, default_value = "demo", requires = "sim")]
    pub mesh: String,
    /// With --sim: material preset (diffuse, textured, glossy, anisotropic, brushed-metal, mixed).
    #[arg(long, default_value = "diffuse", requires = "sim")]
    pub material: String,
    /// With --sim: frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "612x512", requires = "sim", value_parser = parse_resolution)]
    pub resolution: (u32, u32),
    /// With --sim: show a calibration target instead of the object: `board` (a chessboard
    /// standing on the turntable), `chrome-sphere` (a mirror ball off the axis, so turning the
    /// table moves it) or `matte-sphere` (a white ball on the axis). `rig calibrate` uses these.
    #[arg(long, requires = "sim", value_parser = SIM_TARGETS)]
    pub target: Option<String>,
    /// With --sim: a fast turntable and a zero-latency camera (tests, quick demos).
    #[arg(long, requires = "sim")]
    pub fast_sim: bool,
    /// With --sim: the virtual camera's frame rate (default 30, or unlimited with --fast-sim).
    #[arg(long, requires = "sim")]
    pub camera_fps: Option<f64>,
    /// Controller serial port (path or usb:SERIAL) of a real rig: its LEDs, and its turntable
    /// unless --grbl-port names a G-code turntable. Default: rig.toml's `[controller]`.
    // No `requires` between --port, --camera and --calibration: rig.toml may supply the rest.
    #[arg(long, conflicts_with = "sim")]
    pub port: Option<String>,
    /// Camera of a real rig. V4L2 (Linux): a device path (/dev/video0, /dev/v4l/by-id/…) or a
    /// part of its name. nokhwa (Windows, macOS; Linux too): nokhwa:INDEX or nokhwa:NAME, a part
    /// of the name nokhwa lists. GenICam (GigE Vision, USB3 Vision, through Aravis):
    /// aravis:ID, aravis:SERIAL or aravis:ADDRESS, or aravis: for the first one. Either way
    /// exposure and gain are set manually and verified.
    /// Default: rig.toml's `[camera] device`.
    #[arg(long, conflicts_with = "sim")]
    pub camera: Option<String>,
    /// A GRBL (G-code) turntable on this port instead of the controller's own.
    #[arg(long, conflicts_with = "sim")]
    pub grbl_port: Option<String>,
    /// With --resume on a GRBL table without homing switches: the operator's confirmation that
    /// the table now stands at this angle (degrees from its index mark; 0 = on the mark). Such a
    /// table cannot know where it stands after the interruption, so without this the resume is
    /// refused rather than offsetting every remaining view.
    #[arg(long, allow_hyphen_values = true)]
    pub grbl_assume_position_deg: Option<f64>,
    /// The rig's calibration.toml (copied into the scan); required with a real rig. Default:
    /// rig.toml's `calibration`.
    #[arg(long, conflicts_with = "sim")]
    pub calibration: Option<PathBuf>,
    /// The store root; the older spelling of the global --store (which `rig` puts here when
    /// this is absent). `None`: rig.toml's `store`, else ./scans.
    #[arg(long, hide = true)]
    pub out: Option<PathBuf>,
    /// Override the profile's number of views.
    #[arg(long, conflicts_with = "angles")]
    pub views: Option<u32>,
    /// Override the profile's views with these turntable angles, degrees (comma-separated).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub angles: Option<Vec<f64>>,
    /// Override the profile's lights: the first N LEDs.
    #[arg(long)]
    pub lights: Option<u16>,
    /// Override the profile's reference LED: this LED is lit again before and after every
    /// view's lights (frames ref-before.png, ref-after.png), which measures the LEDs' warm-up
    /// and drift through the scan for the priors to correct. Default: the profile's
    /// `reference_led` (the first light).
    #[arg(long, conflicts_with_all = ["resume", "no_reference_led"])]
    pub reference_led: Option<u16>,
    /// No reference frames (the LEDs' drift is then not measured by the scan).
    #[arg(long, conflicts_with = "resume")]
    pub no_reference_led: bool,
    /// With --sim: room light, radiance on every pixel whatever the LEDs do (fault injection;
    /// the dark frames show it). In photometric-stereo units: 0.7 is a lit white surface.
    #[arg(long, requires = "sim")]
    pub sim_ambient: Option<f32>,
    /// With --sim: LED warm-up and drift, START,END,FRAMES: every LED's output starts START
    /// off (0.08 = 8 % bright) and settles to END off (-0.04) over FRAMES lit frames.
    #[arg(
        long,
        requires = "sim",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub sim_led_drift: Option<Vec<f64>>,
    /// Continue the interrupted scan in this folder.
    #[arg(long, conflicts_with_all = ["object", "views", "angles", "lights"])]
    pub resume: Option<PathBuf>,
    /// Capture into exactly this new folder instead of ROOT/OBJECT/TIMESTAMP. `rig queue`
    /// names each scan's folder before starting it, so a crash at any moment leaves no scan
    /// folder the queue does not know of.
    #[arg(long, conflicts_with = "resume", hide = true)]
    pub scan_dir: Option<PathBuf>,
}

impl ScanArgs {
    /// The request these arguments make (checked by [`ScanRequest::validate`] when it runs).
    pub fn into_request(self) -> Result<ScanRequest> {
        let led_drift = match self.sim_led_drift.as_deref() {
            None => None,
            Some(&[start, end, frames]) => Some([start, end, frames]),
            Some(other) => bail!(
                "--sim-led-drift {other:?}: give START,END,FRAMES, START and END relative \
                 output errors between -1 and 1, FRAMES a positive count"
            ),
        };
        let rig = if self.sim {
            RigRequest::Simulated(SimulatedRigRequest {
                mesh: self.mesh,
                material: self.material,
                resolution: self.resolution,
                target: self.target,
                fast: self.fast_sim,
                camera_fps: self.camera_fps,
                ambient: self.sim_ambient,
                led_drift,
            })
        } else {
            RigRequest::Hardware(HardwareRequest {
                port: self.port,
                camera: self.camera,
                grbl_port: self.grbl_port,
                calibration: self.calibration,
            })
        };
        Ok(ScanRequest {
            object: self.object,
            profile: self.profile,
            rig,
            plan: PlanOverrides {
                views: self.views,
                angles_deg: self.angles,
                lights: self.lights,
                reference_led: self.reference_led,
                no_reference_led: self.no_reference_led,
            },
            resume: self.resume,
            scan_dir: self.scan_dir,
            store: self.out,
            grbl_assume_position_deg: self.grbl_assume_position_deg,
            calibration_capture: false,
        })
    }
}

/// `--object`: a name that is one plain folder name of the store ([`check_name`]), so
/// `--object ../x` is refused before anything is created.
fn parse_object_name(text: &str) -> Result<String, String> {
    check_name("object", text)
        .map(|()| text.to_string())
        .map_err(|e| e.to_string())
}

/// `--profile`: the same rule as object names (a profile name is recorded in scan.toml).
fn parse_profile_name(text: &str) -> Result<String, String> {
    check_name("profile", text)
        .map(|()| text.to_string())
        .map_err(|e| e.to_string())
}

/// Where the tensors run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceChoice {
    /// wgpu when the machine has a GPU device node, else the CPU (flex).
    Auto,
    /// burn's wgpu backend. The "on a GPU" defaults below apply only where wgpu finds a
    /// graphics card; on a software driver (lavapipe) the CPU defaults apply.
    Wgpu,
    /// burn's flex backend (pure-Rust CPU).
    Cpu,
}

impl DeviceChoice {
    /// The concrete device. `Auto` looks for a GPU device node rather than asking wgpu, which
    /// would offer a software Vulkan adapter 4–6× slower than flex.
    pub fn resolve(self) -> ComputeDevice {
        let gpu_present = cfg!(target_os = "macos")
            || Path::new("/dev/nvidia0").exists()
            || Path::new("/dev/dri/renderD128").exists();
        match self {
            DeviceChoice::Wgpu => ComputeDevice::Wgpu,
            DeviceChoice::Auto if gpu_present => ComputeDevice::Wgpu,
            _ => ComputeDevice::Cpu,
        }
    }
}

/// Arguments of `rig reconstruct`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig reconstruct scans/cup/20261213-101500                 mesh into scans/cup/…/recon/
  rig reconstruct scans/cup/20261213-101500 --config paper  the paper's MLP (needs a GPU)
  rig reconstruct scans/cup/… --paper                     every setting of the paper
  rig reconstruct scans/cup/… --paper --no-render-loss --no-mask-loss   an ablation (Table 3)
  rig reconstruct /data/DiLiGenT-MV/mvpmsData/bearPNG --out bear/mesh.ply
An interrupted run continues from recon/checkpoint.* when started again with the same
settings (--restart ignores it). On a CPU the defaults are sized for a reduced scan
(12 views × 24 lights, ~200×160) in about ten minutes; a GPU gets the full batch.")]
pub struct ReconstructArgs {
    /// Every setting of the paper (sections 3–4) at once: the 8×256 MLP (`--config paper`),
    /// learning rate 1e-4, 1024 rays from every view per batch, one random light per
    /// iteration, the one-sided mask term with λ_m 0.1, rays drawn uniformly over each image,
    /// β as learned, 100 MC-dropout passes without test-time rotation whose mean is the normal
    /// (not blended with the robust fit's), and MVS on the per-pixel median image. Flags that would change one of these are refused beside it;
    /// the ablation flags (`--no-*-loss`, `--no-uncertainty`) combine with it.
    #[arg(long, conflicts_with_all = [
        "config", "learning_rate", "rays", "views_per_batch", "single_light",
        "mask_outside_only", "lambda_mask", "mc_samples", "rotations", "inside_ray_share",
        "final_beta",
    ])]
    pub paper: bool,
    /// A scan-store folder, or a DiLiGenT-MV object folder (Calib_Results.mat, view_01/ …).
    pub dir: PathBuf,
    /// The mesh to write (binary PLY; an OBJ is written beside it). Default: DIR/recon/mesh.ply
    /// (for a DiLiGenT-MV folder: ./NAME-recon/mesh.ply).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where the tensors run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
    /// Field architecture: fast (hash grid) or paper (8×256 MLP).
    #[arg(long, value_enum, default_value_t = FieldConfigArg::Fast)]
    pub config: FieldConfigArg,
    /// Optimisation steps [default: fast 800 on a CPU, 3000 on a GPU; paper 10000].
    #[arg(long)]
    pub iters: Option<usize>,
    /// Fast configuration: log₂ of the hash table's rows per level [default: 19 on a GPU, 16
    /// on a CPU]. Larger tables mean fewer hash collisions at the fine levels, more memory and a
    /// slower optimiser step.
    #[arg(long, value_parser = clap::value_parser!(u32).range(10..=24))]
    pub hash_table_log2: Option<u32>,
    /// Fast configuration: cells of the finest hash level along the field's cube [default:
    /// 2048 on a GPU, 512 on a CPU].
    #[arg(long, value_parser = clap::value_parser!(u64).range(32..=8192))]
    pub hash_finest: Option<u64>,
    /// Marching-cubes cells along the object's longest side [default: 512 on a GPU, 192 on a
    /// CPU].
    #[arg(long)]
    pub resolution: Option<usize>,
    /// Rays per view per batch [default: 1024 on a GPU (the paper); 64 on a CPU].
    #[arg(long)]
    pub rays: Option<usize>,
    /// Views per batch (0: all) [default: paper 1, as VolSDF's one image per step; fast 4].
    #[arg(long)]
    pub views_per_batch: Option<usize>,
    /// Training samples per ray [default: 64 (the paper) on a GPU, 24 on a CPU].
    #[arg(long)]
    pub samples: Option<usize>,
    /// Peak learning rate [default: fast 5e-3, paper 5e-4].
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Shrink the images by this factor first.
    #[arg(long, default_value_t = 1)]
    pub downsample: u32,
    /// Normal prior.
    #[arg(long, value_enum, default_value_t = PsPriorArg::Cnn)]
    pub ps: PsPriorArg,
    /// MC-dropout passes of the CNN prior: their spread is its uncertainty.
    #[arg(long, default_value_t = DEFAULT_MC_SAMPLES)]
    pub mc_samples: usize,
    /// Passes of the CNN prior without dropout, the lights turned by evenly spread angles:
    /// their mean is its normal (0: the MC-dropout passes' mean, as in the paper).
    #[arg(long, default_value_t = DEFAULT_ROTATIONS)]
    pub rotations: usize,
    /// τ_ps: a normal is confident where its variance's L1 norm is below this.
    #[arg(long, default_value_t = DEFAULT_TAU)]
    pub tau_ps: f32,
    /// A CNN normal is confident only where the robust fit's normal lies within this many
    /// degrees of it (inf: no such check; --no-uncertainty drops it with the other checks).
    #[arg(long, default_value_t = DEFAULT_MAX_DISAGREEMENT_DEG, value_name = "DEGREES")]
    pub max_disagreement: f32,
    /// The CNN prior's normal is the network's alone, not the robust fit's where its
    /// Lambertian shading explains all but 2 % of the pixel's light and the two differ by 5°
    /// or more, or all but 7 % and they disagree beyond --max-disagreement.
    #[arg(long)]
    pub no_fit_blend: bool,
    /// τ_mvs: a depth is confident where its softmax probability reaches this.
    #[arg(long, default_value_t = MvsOptions::default().tau)]
    pub tau_mvs: f32,
    /// Turn the MVS term off (and skip multi-view stereo).
    #[arg(long)]
    pub no_mvs_loss: bool,
    /// Turn the PS term off (and skip photometric stereo).
    #[arg(long)]
    pub no_ps_loss: bool,
    /// Turn the rendering term off.
    #[arg(long)]
    pub no_render_loss: bool,
    /// Turn the mask term off.
    #[arg(long)]
    pub no_mask_loss: bool,
    /// Turn the Eikonal term off.
    #[arg(long)]
    pub no_eikonal: bool,
    /// The paper's "without uncertainty" ablation (Table 3): every estimated normal and every
    /// geometrically consistent depth counts as confident, whatever its variance (τ_ps) or
    /// probability (τ_mvs).
    #[arg(long)]
    pub no_uncertainty: bool,
    /// λ_m, the mask term's weight (the paper's is 0.1, for its one-sided term).
    #[arg(long, default_value_t = 0.5)]
    pub lambda_mask: f64,
    /// λ_e, the Eikonal term's weight.
    #[arg(long, default_value_t = 1.0)]
    pub lambda_eikonal: f64,
    /// The paper's rendering variant: one random light per iteration for all views (instead of
    /// a random light per ray, which covers every light).
    #[arg(long)]
    pub single_light: bool,
    /// Ceiling of VolSDF's β at the end, in units of the object's bounding radius (0: as
    /// learned). Annealed from the initial 0.1 over the first three quarters of the run, so the
    /// density sharpens onto the surface instead of keeping it a few β inside the silhouettes.
    #[arg(long, default_value_t = 0.005)]
    pub final_beta: f64,
    /// Share of the training rays drawn from inside the masks; of the rest, two thirds come
    /// from a thin band of background along the silhouettes and one third from the remaining
    /// background. 0 draws every ray uniformly from the image (the object then gets only about
    /// a fifth of them).
    #[arg(long, default_value_t = 0.7, value_parser = parse_share)]
    pub inside_ray_share: f64,
    /// The paper's one-sided mask term: only keep rays outside the masks from meeting the
    /// surface. By default rays inside must also meet it: otherwise only the photometric terms
    /// keep the silhouettes from shrinking inward, and the meshes come out deflated.
    #[arg(long)]
    pub mask_outside_only: bool,
    /// Seed of the initialisation and of the batches.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Ignore an existing checkpoint and start afresh.
    #[arg(long)]
    pub restart: bool,
    /// Save a checkpoint every this many iterations.
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Record a loss-curve point every this many iterations.
    #[arg(long, default_value_t = 25)]
    pub log_every: usize,
}

/// A share between 0 and 1.
fn parse_share(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v} is not between 0 and 1")),
        Err(e) => Err(format!("{text:?} is not a number: {e}")),
    }
}

/// Where the CNN runs (`--device` of `rig normals` and `rig train-ps`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ComputeDeviceArg {
    /// burn's pure-Rust CPU backend (flex); faster than wgpu on a software Vulkan driver.
    Cpu,
    /// burn's wgpu backend on the default adapter (a real GPU).
    Wgpu,
}

impl From<ComputeDeviceArg> for ComputeDevice {
    fn from(arg: ComputeDeviceArg) -> Self {
        match arg {
            ComputeDeviceArg::Cpu => ComputeDevice::Cpu,
            ComputeDeviceArg::Wgpu => ComputeDevice::Wgpu,
        }
    }
}

/// Which per-view image the MVS sweep matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MvsImageArg {
    /// The per-pixel median over the view's stack (the paper's multi-view image).
    Median,
    /// The least-squares photometric-stereo albedo: the shading, which moves with the view
    /// because the lights turn with the camera, divided out, so only the surface's texture is
    /// matched (needs at least three lights).
    Albedo,
}

impl From<MvsImageArg> for MvsImage {
    fn from(arg: MvsImageArg) -> Self {
        match arg {
            MvsImageArg::Median => MvsImage::Median,
            MvsImageArg::Albedo => MvsImage::Albedo,
        }
    }
}

/// Where the MVS sweep's tensors live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MvsDeviceArg {
    /// wgpu when the machine has a GPU device node, else the CPU.
    Auto,
    /// burn's wgpu backend (Vulkan/Metal/DX12; on a machine without a GPU, a software adapter).
    Wgpu,
    /// burn's flex backend: pure-Rust CPU.
    Cpu,
}

impl From<MvsDeviceArg> for MvsDevice {
    fn from(arg: MvsDeviceArg) -> Self {
        match arg {
            MvsDeviceArg::Auto => MvsDevice::Auto,
            MvsDeviceArg::Wgpu => MvsDevice::Wgpu,
            MvsDeviceArg::Cpu => MvsDevice::Cpu,
        }
    }
}

/// Which photometric-stereo method gives the reconstruction's normal prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PsPriorArg {
    /// The CNN with MC dropout: confident where its variance is under τ_ps (the paper).
    Cnn,
    /// Robust least squares (shadows and highlights rejected); every estimated pixel counts as
    /// confident, since it has no uncertainty of its own.
    Robust,
    /// Plain least squares (Woodham); every estimated pixel counts as confident.
    LeastSquares,
}

impl From<PsPriorArg> for PsPrior {
    fn from(arg: PsPriorArg) -> Self {
        match arg {
            PsPriorArg::Cnn => PsPrior::Cnn,
            PsPriorArg::Robust => PsPrior::Robust,
            PsPriorArg::LeastSquares => PsPrior::LeastSquares,
        }
    }
}

/// Which field architecture the reconstruction fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FieldConfigArg {
    /// The paper's: 8×256 MLP with Fourier features, 4×256 radiance MLP.
    Paper,
    /// Multi-resolution hash grid with small MLPs.
    Fast,
}

impl From<FieldConfigArg> for FieldConfig {
    fn from(arg: FieldConfigArg) -> Self {
        match arg {
            FieldConfigArg::Paper => FieldConfig::Paper,
            FieldConfigArg::Fast => FieldConfig::Fast,
        }
    }
}
