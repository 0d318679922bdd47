//! The small blocking [`Device`] trait the nokhwa backend's logic runs on: nokhwa's camera
//! implements it, the tests fake it; and closing a camera without its panics.

use super::format::NokhwaFormat;
use crate::camera::panic_message;
use nokhwa::utils::{
    ApiBackend, CameraControl, ControlValueSetter, KnownCameraControl, RequestedFormat,
    RequestedFormatType,
};
use nokhwa::{Buffer, NokhwaError};
use std::panic::{AssertUnwindSafe, catch_unwind};

/// What the backend logic needs of a nokhwa camera. nokhwa's [`nokhwa::Camera`] implements it;
/// tests fake it.
pub(crate) trait Device {
    /// nokhwa's backend (it decides how exposure and gain are driven).
    fn backend(&self) -> ApiBackend;
    /// The formats the camera offers.
    fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError>;
    /// Sets the format; returns the one in use afterwards.
    fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError>;
    /// A control's description, current value and flags.
    fn control(&self, control: KnownCameraControl) -> Result<CameraControl, NokhwaError>;
    /// Sets a control.
    fn set_control(
        &mut self,
        control: KnownCameraControl,
        value: ControlValueSetter,
    ) -> Result<(), NokhwaError>;
    /// Starts streaming.
    fn open_stream(&mut self) -> Result<(), NokhwaError>;
    /// The next frame (blocks until one arrives).
    fn frame(&mut self) -> Result<Buffer, NokhwaError>;
}

impl Device for nokhwa::Camera {
    fn backend(&self) -> ApiBackend {
        nokhwa::Camera::backend(self)
    }

    fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError> {
        Ok(self
            .compatible_camera_formats()?
            .iter()
            .map(NokhwaFormat::of)
            .collect())
    }

    fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError> {
        let wanted = [format.frame_format];
        let exact = RequestedFormatType::Exact(format.camera_format());
        self.set_camera_requset(RequestedFormat::with_formats(exact, &wanted))?;
        Ok(NokhwaFormat::of(&self.refresh_camera_format()?))
    }

    fn control(&self, control: KnownCameraControl) -> Result<CameraControl, NokhwaError> {
        self.camera_control(control)
    }

    fn set_control(
        &mut self,
        control: KnownCameraControl,
        value: ControlValueSetter,
    ) -> Result<(), NokhwaError> {
        self.set_camera_control(control, value)
    }

    fn open_stream(&mut self) -> Result<(), NokhwaError> {
        nokhwa::Camera::open_stream(self)
    }

    fn frame(&mut self) -> Result<Buffer, NokhwaError> {
        nokhwa::Camera::frame(self)
    }
}

/// Drops a nokhwa camera, which stops its stream and panics if that fails: a camera that went
/// away must not take the thread down with it.
pub(super) fn close_quietly<T>(camera: T) {
    if let Err(panic) = catch_unwind(AssertUnwindSafe(move || drop(camera))) {
        tracing::warn!(
            error = panic_message(&*panic),
            "closing the nokhwa camera failed"
        );
    }
}
