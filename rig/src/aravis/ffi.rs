//! The part of libaravis-0.8's C API this backend calls, loaded at run time with `libloading`
//! so that building the rig needs neither Aravis nor GLib, and a machine without them gets a
//! clear error (naming the Debian package) instead of a link failure.
//!
//! Every function pointer is resolved once, when the library is first needed
//! ([`library`]); the libraries stay loaded for the life of the process (GLib's type system
//! cannot be unloaded).

use std::ffi::{CStr, CString, c_char, c_double, c_int, c_uint, c_void};
use std::sync::OnceLock;

/// `GError`: what every fallible Aravis call reports.
#[repr(C)]
pub(crate) struct GError {
    pub domain: u32,
    pub code: c_int,
    pub message: *const c_char,
}

/// Opaque Aravis objects.
pub(crate) enum ArvCamera {}
pub(crate) enum ArvStream {}
pub(crate) enum ArvBuffer {}

/// `ARV_BUFFER_STATUS_SUCCESS`.
pub(crate) const BUFFER_STATUS_SUCCESS: c_int = 0;
/// `ARV_ACQUISITION_MODE_CONTINUOUS`.
pub(crate) const ACQUISITION_MODE_CONTINUOUS: c_int = 1;
/// `ARV_AUTO_OFF`.
pub(crate) const AUTO_OFF: c_int = 0;

type Err = *mut *mut GError;

/// The resolved functions. Field names are the C names without the `arv_` prefix.
#[allow(clippy::type_complexity)]
pub(crate) struct Aravis {
    pub update_device_list: unsafe extern "C" fn(),
    pub get_n_devices: unsafe extern "C" fn() -> c_uint,
    pub get_device_id: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub get_device_vendor: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub get_device_model: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub get_device_serial_nbr: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub get_device_address: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub get_device_protocol: unsafe extern "C" fn(c_uint) -> *const c_char,
    pub camera_new: unsafe extern "C" fn(*const c_char, Err) -> *mut ArvCamera,
    pub camera_get_vendor_name: unsafe extern "C" fn(*mut ArvCamera, Err) -> *const c_char,
    pub camera_get_model_name: unsafe extern "C" fn(*mut ArvCamera, Err) -> *const c_char,
    pub camera_get_device_serial_number: unsafe extern "C" fn(*mut ArvCamera, Err) -> *const c_char,
    pub camera_get_device_id: unsafe extern "C" fn(*mut ArvCamera, Err) -> *const c_char,
    pub camera_get_region:
        unsafe extern "C" fn(*mut ArvCamera, *mut c_int, *mut c_int, *mut c_int, *mut c_int, Err),
    pub camera_get_payload: unsafe extern "C" fn(*mut ArvCamera, Err) -> c_uint,
    pub camera_dup_available_pixel_formats:
        unsafe extern "C" fn(*mut ArvCamera, *mut c_uint, Err) -> *mut i64,
    pub camera_set_pixel_format: unsafe extern "C" fn(*mut ArvCamera, u32, Err),
    pub camera_get_pixel_format: unsafe extern "C" fn(*mut ArvCamera, Err) -> u32,
    pub camera_set_exposure_time: unsafe extern "C" fn(*mut ArvCamera, c_double, Err),
    pub camera_get_exposure_time: unsafe extern "C" fn(*mut ArvCamera, Err) -> c_double,
    pub camera_set_exposure_time_auto: unsafe extern "C" fn(*mut ArvCamera, c_int, Err),
    pub camera_set_gain_auto: unsafe extern "C" fn(*mut ArvCamera, c_int, Err),
    pub camera_set_acquisition_mode: unsafe extern "C" fn(*mut ArvCamera, c_int, Err),
    pub camera_is_feature_available:
        unsafe extern "C" fn(*mut ArvCamera, *const c_char, Err) -> c_int,
    pub camera_set_string: unsafe extern "C" fn(*mut ArvCamera, *const c_char, *const c_char, Err),
    pub camera_get_string:
        unsafe extern "C" fn(*mut ArvCamera, *const c_char, Err) -> *const c_char,
    pub camera_set_float: unsafe extern "C" fn(*mut ArvCamera, *const c_char, c_double, Err),
    pub camera_get_float: unsafe extern "C" fn(*mut ArvCamera, *const c_char, Err) -> c_double,
    pub camera_set_integer: unsafe extern "C" fn(*mut ArvCamera, *const c_char, i64, Err),
    pub camera_get_integer: unsafe extern "C" fn(*mut ArvCamera, *const c_char, Err) -> i64,
    pub camera_get_integer_bounds:
        unsafe extern "C" fn(*mut ArvCamera, *const c_char, *mut i64, *mut i64, Err),
    pub camera_set_boolean: unsafe extern "C" fn(*mut ArvCamera, *const c_char, c_int, Err),
    pub camera_software_trigger: unsafe extern "C" fn(*mut ArvCamera, Err),
    pub camera_start_acquisition: unsafe extern "C" fn(*mut ArvCamera, Err),
    pub camera_stop_acquisition: unsafe extern "C" fn(*mut ArvCamera, Err),
    pub camera_create_stream:
        unsafe extern "C" fn(*mut ArvCamera, *mut c_void, *mut c_void, Err) -> *mut ArvStream,
    pub buffer_new: unsafe extern "C" fn(usize, *mut c_void) -> *mut ArvBuffer,
    pub stream_push_buffer: unsafe extern "C" fn(*mut ArvStream, *mut ArvBuffer),
    pub stream_timeout_pop_buffer: unsafe extern "C" fn(*mut ArvStream, u64) -> *mut ArvBuffer,
    pub stream_try_pop_buffer: unsafe extern "C" fn(*mut ArvStream) -> *mut ArvBuffer,
    pub buffer_get_status: unsafe extern "C" fn(*mut ArvBuffer) -> c_int,
    pub buffer_get_data: unsafe extern "C" fn(*mut ArvBuffer, *mut usize) -> *const c_void,
    pub buffer_get_frame_id: unsafe extern "C" fn(*mut ArvBuffer) -> u64,
    pub buffer_get_timestamp: unsafe extern "C" fn(*mut ArvBuffer) -> u64,
    pub buffer_get_image_width: unsafe extern "C" fn(*mut ArvBuffer) -> c_int,
    pub buffer_get_image_height: unsafe extern "C" fn(*mut ArvBuffer) -> c_int,
    pub buffer_get_image_pixel_format: unsafe extern "C" fn(*mut ArvBuffer) -> u32,
    pub g_object_unref: unsafe extern "C" fn(*mut c_void),
    pub g_error_free: unsafe extern "C" fn(*mut GError),
    pub g_free: unsafe extern "C" fn(*mut c_void),
    _libraries: Vec<libloading::Library>,
}

/// The file names tried for libaravis-0.8, GLib and GObject, per platform.
#[cfg(target_os = "macos")]
const NAMES: [&[&str]; 3] = [
    &["libaravis-0.8.0.dylib", "libaravis-0.8.dylib"],
    &["libglib-2.0.0.dylib"],
    &["libgobject-2.0.0.dylib"],
];
#[cfg(windows)]
const NAMES: [&[&str]; 3] = [
    &["libaravis-0.8-0.dll", "aravis-0.8-0.dll"],
    &["libglib-2.0-0.dll", "glib-2.0-0.dll"],
    &["libgobject-2.0-0.dll", "gobject-2.0-0.dll"],
];
#[cfg(not(any(target_os = "macos", windows)))]
const NAMES: [&[&str]; 3] = [
    &["libaravis-0.8.so.0", "libaravis-0.8.so"],
    &["libglib-2.0.so.0"],
    &["libgobject-2.0.so.0"],
];

fn open_any(names: &[&str]) -> Result<libloading::Library, String> {
    let mut reasons = Vec::new();
    for name in names {
        // SAFETY: loading Aravis/GLib runs only their ELF constructors (GLib's type system
        // set-up), which have no preconditions.
        match unsafe { libloading::Library::new(name) } {
            Ok(library) => return Ok(library),
            Err(e) => reasons.push(format!("{name}: {e}")),
        }
    }
    Err(reasons.join("; "))
}

macro_rules! resolve {
    ($lib:expr, $name:literal) => {{
        // SAFETY: the symbol's C signature is the one declared for the field it fills (from
        // arv*.h / glib of Aravis 0.8), and the library it comes from is kept loaded.
        let symbol = unsafe { $lib.get(concat!($name, "\0").as_bytes()) }
            .map_err(|e| format!("{}: {e}", $name))?;
        *symbol
    }};
}

impl Aravis {
    fn load() -> Result<Self, String> {
        let aravis = open_any(NAMES[0])?;
        let glib = open_any(NAMES[1])?;
        let gobject = open_any(NAMES[2])?;
        let a = &aravis;
        Ok(Self {
            update_device_list: resolve!(a, "arv_update_device_list"),
            get_n_devices: resolve!(a, "arv_get_n_devices"),
            get_device_id: resolve!(a, "arv_get_device_id"),
            get_device_vendor: resolve!(a, "arv_get_device_vendor"),
            get_device_model: resolve!(a, "arv_get_device_model"),
            get_device_serial_nbr: resolve!(a, "arv_get_device_serial_nbr"),
            get_device_address: resolve!(a, "arv_get_device_address"),
            get_device_protocol: resolve!(a, "arv_get_device_protocol"),
            camera_new: resolve!(a, "arv_camera_new"),
            camera_get_vendor_name: resolve!(a, "arv_camera_get_vendor_name"),
            camera_get_model_name: resolve!(a, "arv_camera_get_model_name"),
            camera_get_device_serial_number: resolve!(a, "arv_camera_get_device_serial_number"),
            camera_get_device_id: resolve!(a, "arv_camera_get_device_id"),
            camera_get_region: resolve!(a, "arv_camera_get_region"),
            camera_get_payload: resolve!(a, "arv_camera_get_payload"),
            camera_dup_available_pixel_formats: resolve!(
                a,
                "arv_camera_dup_available_pixel_formats"
            ),
            camera_set_pixel_format: resolve!(a, "arv_camera_set_pixel_format"),
            camera_get_pixel_format: resolve!(a, "arv_camera_get_pixel_format"),
            camera_set_exposure_time: resolve!(a, "arv_camera_set_exposure_time"),
            camera_get_exposure_time: resolve!(a, "arv_camera_get_exposure_time"),
            camera_set_exposure_time_auto: resolve!(a, "arv_camera_set_exposure_time_auto"),
            camera_set_gain_auto: resolve!(a, "arv_camera_set_gain_auto"),
            camera_set_acquisition_mode: resolve!(a, "arv_camera_set_acquisition_mode"),
            camera_is_feature_available: resolve!(a, "arv_camera_is_feature_available"),
            camera_set_string: resolve!(a, "arv_camera_set_string"),
            camera_get_string: resolve!(a, "arv_camera_get_string"),
            camera_set_float: resolve!(a, "arv_camera_set_float"),
            camera_get_float: resolve!(a, "arv_camera_get_float"),
            camera_set_integer: resolve!(a, "arv_camera_set_integer"),
            camera_get_integer: resolve!(a, "arv_camera_get_integer"),
            camera_get_integer_bounds: resolve!(a, "arv_camera_get_integer_bounds"),
            camera_set_boolean: resolve!(a, "arv_camera_set_boolean"),
            camera_software_trigger: resolve!(a, "arv_camera_software_trigger"),
            camera_start_acquisition: resolve!(a, "arv_camera_start_acquisition"),
            camera_stop_acquisition: resolve!(a, "arv_camera_stop_acquisition"),
            camera_create_stream: resolve!(a, "arv_camera_create_stream"),
            buffer_new: resolve!(a, "arv_buffer_new"),
            stream_push_buffer: resolve!(a, "arv_stream_push_buffer"),
            stream_timeout_pop_buffer: resolve!(a, "arv_stream_timeout_pop_buffer"),
            stream_try_pop_buffer: resolve!(a, "arv_stream_try_pop_buffer"),
            buffer_get_status: resolve!(a, "arv_buffer_get_status"),
            buffer_get_data: resolve!(a, "arv_buffer_get_data"),
            buffer_get_frame_id: resolve!(a, "arv_buffer_get_frame_id"),
            buffer_get_timestamp: resolve!(a, "arv_buffer_get_timestamp"),
            buffer_get_image_width: resolve!(a, "arv_buffer_get_image_width"),
            buffer_get_image_height: resolve!(a, "arv_buffer_get_image_height"),
            buffer_get_image_pixel_format: resolve!(a, "arv_buffer_get_image_pixel_format"),
            g_object_unref: resolve!(&gobject, "g_object_unref"),
            g_error_free: resolve!(&glib, "g_error_free"),
            g_free: resolve!(&glib, "g_free"),
            _libraries: vec![aravis, glib, gobject],
        })
    }

    /// Runs a fallible Aravis call, turning its `GError` into the message it carries.
    pub(crate) fn call<T>(&self, f: impl FnOnce(Err) -> T) -> Result<T, String> {
        let mut error: *mut GError = std::ptr::null_mut();
        let value = f(&mut error);
        if error.is_null() {
            return Ok(value);
        }
        // SAFETY: a non-null GError set by Aravis is a valid GError whose message is a
        // NUL-terminated string (or null); we own it and free it once.
        let message = unsafe {
            let message = text((*error).message).unwrap_or_else(|| "unknown error".into());
            (self.g_error_free)(error);
            message
        };
        Err(message)
    }
}

/// A C string Aravis owns, copied (`None` for null).
pub(crate) fn text(ptr: *const c_char) -> Option<String> {
    // SAFETY: Aravis returns null or a NUL-terminated string that lives at least until the next
    // call on the same object; it is copied at once.
    (!ptr.is_null()).then(|| {
        unsafe { CStr::from_ptr(ptr) }
            .to_string_lossy()
            .into_owned()
    })
}

/// A feature name or value as a C string (names never hold NUL; one that does becomes empty).
pub(crate) fn c(text: &str) -> CString {
    CString::new(text).unwrap_or_default()
}

/// Aravis, loaded on first use; the error names what was tried.
pub(crate) fn library() -> Result<&'static Aravis, String> {
    static LIBRARY: OnceLock<Result<Aravis, String>> = OnceLock::new();
    LIBRARY
        .get_or_init(Aravis::load)
        .as_ref()
        .map_err(Clone::clone)
}
