//! Naming serial ports: by path, or by USB serial number (stable across re-plugging, unlike
//! `/dev/ttyACM0`), listing those that exist, and opening one as a reader and writer pair.
//! Its error ([`PortError`]) is its own; each serial driver (the controller, GRBL) turns it into
//! its own error, naming the port the same way.

use serialport::SerialPortType;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// What went wrong finding or opening a serial port.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    /// The named port does not exist.
    #[error("serial port {port} does not exist; {}", describe_ports(available))]
    NotFound {
        /// The port as the user named it.
        port: String,
        /// Ports that do exist, for the message.
        available: Vec<String>,
    },
    /// The port exists but could not be opened (permissions, in use by another program).
    #[error("cannot open serial port {port}: {source}")]
    Open {
        /// The port path.
        port: String,
        /// What the OS said.
        #[source]
        source: serialport::Error,
    },
}

/// "ports that exist: …", or that there are none: the tail of every port-not-found message.
fn describe_ports(available: &[String]) -> String {
    if available.is_empty() {
        "no serial ports were found on this machine".to_string()
    } else {
        format!("ports that exist: {}", available.join(", "))
    }
}

/// How the user names the controller's port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PortSelector {
    /// A device path such as `/dev/ttyACM0` or a `/dev/serial/by-id/…` link.
    Path(PathBuf),
    /// The USB serial number of the controller's USB-serial interface (`usb:SERIAL`).
    UsbSerial(String),
}

impl FromStr for PortSelector {
    type Err = std::convert::Infallible;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Ok(match text.strip_prefix("usb:") {
            Some(serial) => PortSelector::UsbSerial(serial.to_string()),
            None => PortSelector::Path(PathBuf::from(text)),
        })
    }
}

impl fmt::Display for PortSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PortSelector::Path(path) => write!(f, "{}", path.display()),
            PortSelector::UsbSerial(serial) => write!(f, "usb:{serial}"),
        }
    }
}

impl PortSelector {
    /// The device path this selector names now, or [`PortError::NotFound`] listing the ports
    /// that exist.
    pub fn resolve(&self) -> Result<PathBuf, PortError> {
        let not_found = || PortError::NotFound {
            port: self.to_string(),
            available: available_ports(),
        };
        match self {
            PortSelector::Path(path) if Path::new(path).exists() => Ok(path.clone()),
            PortSelector::Path(_) => Err(not_found()),
            PortSelector::UsbSerial(wanted) => serialport::available_ports()
                .unwrap_or_default()
                .into_iter()
                .find(|port| match &port.port_type {
                    SerialPortType::UsbPort(usb) => usb.serial_number.as_deref() == Some(wanted),
                    _ => false,
                })
                .map(|port| PathBuf::from(port.port_name))
                .ok_or_else(not_found),
        }
    }
}

/// One handle of an open serial port.
pub(crate) type SerialHandle = Box<dyn serialport::SerialPort>;

/// Opens `path` as a writer/reader pair of handles (the reader for a dedicated thread), with
/// the given time-outs, and discards whatever an earlier session left in the buffers.
pub(crate) fn open_split(
    path: &str,
    baud_rate: u32,
    read_timeout: std::time::Duration,
    write_timeout: std::time::Duration,
) -> Result<(SerialHandle, SerialHandle), PortError> {
    let open = || -> serialport::Result<_> {
        let mut writer = serialport::new(path, baud_rate)
            .timeout(read_timeout)
            .open()?;
        let reader = writer.try_clone()?;
        writer.set_timeout(write_timeout)?;
        let _ = writer.clear(serialport::ClearBuffer::All);
        Ok((writer, reader))
    };
    open().map_err(|source| PortError::Open {
        port: path.to_string(),
        source,
    })
}

/// Serial ports on this machine, each as `path` or `path (usb:SERIAL, product)`.
pub fn available_ports() -> Vec<String> {
    serialport::available_ports()
        .unwrap_or_default()
        .into_iter()
        .map(|port| match port.port_type {
            SerialPortType::UsbPort(usb) => {
                let serial = usb.serial_number.map(|s| format!("usb:{s}"));
                let product = usb.product;
                let details: Vec<String> = serial.into_iter().chain(product).collect();
                if details.is_empty() {
                    port.port_name
                } else {
                    format!("{} ({})", port.port_name, details.join(", "))
                }
            }
            _ => port.port_name,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn usb_prefix_selects_by_serial_number() {
        assert_eq!(
            "usb:A1B2".parse(),
            Ok(PortSelector::UsbSerial("A1B2".into()))
        );
        assert_eq!(
            "/dev/ttyACM0".parse(),
            Ok(PortSelector::Path("/dev/ttyACM0".into()))
        );
    }

    #[test]
    fn a_missing_port_is_named_in_the_error() {
        let selector: PortSelector = "/dev/does-not-exist-rig".parse().unwrap();
        let message = selector.resolve().unwrap_err().to_string();
        assert!(message.contains("/dev/does-not-exist-rig"), "{message}");
        assert!(message.contains("ports"), "{message}");
    }
}
