//! Argument types several commands share: `rig scan`'s (which `rig queue add scan` takes
//! whole) with their conversion into a [`ScanRequest`], and the reconstruction's choices as
//! the command line spells them. The libraries beneath know nothing of clap: the commands
//! take these and convert them into the libraries' typed options.

use crate::scan::{
    HardwareRequest, PlanOverrides, RigRequest, SIM_TARGETS, ScanRequest, SimulatedRigRequest,
    parse_resolution,
};
use crate::store::check_name;
use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use reconstruction::priors::cnn::ComputeDevice;
use reconstruction::priors::mvs::{MvsDevice, MvsImage};
use reconstruction::recon::data::PsPrior;
use reconstruction::recon::pipeline::FieldConfig;
use std::path::PathBuf;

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
    /// With --sim: material preset (diffuse, textured, glossy, anisotropic, mixed).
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
