//! The error of the hardware traits ([`HardwareError`]): what any driver's failure is where the
//! sequencer and the application meet it.
//!
//! It names no driver. Each driver has an error type of its own, in its own module, that
//! implements [`DeviceError`] (saying whether retrying can help); it travels inside
//! [`HardwareError::Device`] whole, message, source and variant, and
//! [`HardwareError::downcast_ref`] gets it back. So drivers depend on this module, and this
//! module on none of them.

use std::error::Error;
use std::fmt;
use std::time::Duration;

/// A driver's own error type, as [`HardwareError`] carries it.
pub trait DeviceError: Error + Send + Sync + 'static {
    /// Whether trying again later (a resume, a queue's retry) can succeed. Yes unless the
    /// driver knows better: a device that timed out, vanished or failed in a way the driver
    /// does not know usually works again after reopening.
    fn retry_can_help(&self) -> bool {
        true
    }
}

/// A driver's error inside [`HardwareError::Device`]: displays as the driver's error, with its
/// source.
pub struct DeviceFailure(Box<dyn DeviceError>);

impl fmt::Display for DeviceFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl fmt::Debug for DeviceFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl Error for DeviceFailure {
    fn source(&self) -> Option<&(dyn Error + 'static)> {
        self.0.source()
    }
}

/// The error of the hardware traits: any driver's failure.
#[derive(Debug, thiserror::Error)]
pub enum HardwareError {
    /// A driver's own error (the serial controller's, a GRBL turntable's, a camera
    /// backend's), whole: [`HardwareError::downcast_ref`] gets it back as its type.
    #[error(transparent)]
    Device(DeviceFailure),
    /// A camera failed to deliver a frame in time.
    #[error("camera {device} delivered no frame within {waited:?}")]
    CameraTimeout {
        /// The camera.
        device: String,
        /// How long it was given.
        waited: Duration,
    },
    /// A camera failed otherwise.
    #[error("camera {device}: {message}")]
    Camera {
        /// The camera.
        device: String,
        /// What went wrong.
        message: String,
    },
    /// Every take of a frame had its lighting disturbed (a fault, the safety cut-off, a
    /// restart or a lost link during the exposure); none was kept.
    #[error(
        "{what} during each of {attempts} takes of this frame; none was kept (a disturbance at every take is no passing event: check the controller and its cable)"
    )]
    Disturbed {
        /// The last disturbance.
        what: String,
        /// Takes tried.
        attempts: u32,
    },
    /// The device cannot do what was asked (e.g. strobes without a trigger line).
    #[error("{device} does not support {capability}")]
    Unsupported {
        /// The device.
        device: String,
        /// What it lacks.
        capability: &'static str,
    },
}

impl<E: DeviceError> From<E> for HardwareError {
    fn from(error: E) -> Self {
        HardwareError::Device(DeviceFailure(Box::new(error)))
    }
}

impl HardwareError {
    /// Whether trying again later can succeed (see [`DeviceError::retry_can_help`]): a
    /// missing capability cannot; a driver's error says for itself; a camera that timed out or
    /// failed otherwise can, as a camera that stopped streaming usually streams again after
    /// reopening.
    pub fn retry_can_help(&self) -> bool {
        match self {
            HardwareError::Device(DeviceFailure(error)) => error.retry_can_help(),
            HardwareError::Unsupported { .. } => false,
            _ => true,
        }
    }

    /// The driver's own error, if this is one of type `E`.
    pub fn downcast_ref<E: DeviceError>(&self) -> Option<&E> {
        match self {
            HardwareError::Device(DeviceFailure(error)) => {
                let error: &(dyn Error + 'static) = &**error;
                error.downcast_ref()
            }
            _ => None,
        }
    }

    /// The driver's own error, if this is one of type `E`; else this error as it was.
    pub fn downcast<E: DeviceError>(self) -> Result<E, Self> {
        if self.downcast_ref::<E>().is_none() {
            return Err(self);
        }
        let HardwareError::Device(DeviceFailure(error)) = self else {
            unreachable!("downcast_ref found a driver's error");
        };
        let error: Box<dyn Error + Send + Sync> = error;
        Ok(*error
            .downcast::<E>()
            .unwrap_or_else(|_| unreachable!("downcast_ref found an E")))
    }
}
