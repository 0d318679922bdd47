//! The simulated rig: everything that stands in for hardware, so every path of the system runs
//! and is tested without a rig.
//!
//! - [`controller`]: the real controller state machine of `firmware-protocol`, driven in real
//!   time behind a pseudo-terminal, with fault injection (corrupted and dropped bytes, slow
//!   replies, stalls, unplugging). The host driver talks to it exactly as to the hardware.
//! - The renderer: meshes and their BVH (from the `formats` crate), [`material`]s (Lambertian, GGX isotropic and
//!   anisotropic, mixtures), [`lights`] (distant or near LEDs), the [`sensor`] model, and
//!   [`render`] (primary rays, shading, shadows, one bounce), with [`scene`] geometry and the
//!   procedural [`demo`] object; [`synthetic`] puts them together into a scan with exact
//!   ground truth and calibration.
//! - [`camera`]: the virtual camera (renders what the simulated firmware's state shows) and
//!   dataset replay; [`targets`]: calibration targets (chessboard, chrome and matte spheres)
//!   with exact ground truth; [`simulated_rig`] assembles the whole simulated [`Rig`](::rig::Rig).
//! - [`emulated_board`]: the real controller firmware cross-built and booted in QEMU, with the
//!   output probe a virtual camera renders from.
//! - The file formats it reads and writes (meshes, the DiLiGenT-MV layout, NPY ground truth)
//!   live in the `formats` crate, shared with the reconstruction.
//!
//! What it is not: a mock. It speaks the wire protocol over a real tty, and the state it
//! exposes (turntable position, lit LEDs) is the firmware state machine's own.

pub mod camera;
pub mod controller;
pub mod demo;
pub mod emulated_board;
pub mod grbl;
pub mod lights;
pub mod material;
mod pty;
pub mod render;
pub mod scene;
pub mod sensor;
pub mod simulated_rig;
pub mod synthetic;
pub mod targets;

pub use camera::{
    CameraBehaviour, FrameSource, LedDrift, RadianceSource, ReplayCamera, RigState, RigView,
    SyntheticScanSource, VirtualCamera,
};
pub use controller::{
    ExecutedRequest, FaultInjection, SimController, SimControllerConfig, SimError,
};
pub use grbl::{FakeGrbl, FakeGrblConfig, FakeGrblStatus, Personality};
pub use simulated_rig::{SimulateRig, SimulatedRig, SimulatedRigConfig};
