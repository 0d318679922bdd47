//! The nokhwa backend against fake nokhwa devices that behave like its V4L2 and Media
//! Foundation backends: control negotiation, format choice, conversion, selection, and the
//! camera on the shared worker (time-out, re-open with its settings).

use super::controls::*;
use super::device::*;
use super::format::*;
use super::select::*;
use super::stream::*;
use super::*;
use crate::pixel::has_huffman_tables;
use crate::sync::lock_unpoisoned as lock;
use nokhwa::utils::Resolution;
use nokhwa::utils::{
    ApiBackend, CameraControl, CameraIndex, ControlValueDescription, ControlValueSetter,
    FrameFormat, KnownCameraControl, KnownCameraControlFlag,
};
use nokhwa::{Buffer, NokhwaError};
use std::sync::Mutex as StdMutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

const AUTO_EXPOSURE: KnownCameraControl = KnownCameraControl::Other(V4L2_CID_EXPOSURE_AUTO);
const EXPOSURE_ABSOLUTE: KnownCameraControl = KnownCameraControl::Other(V4L2_CID_EXPOSURE_ABSOLUTE);
const AUTOGAIN: KnownCameraControl = KnownCameraControl::Other(V4L2_CID_AUTOGAIN);
/// `V4L2_EXPOSURE_APERTURE_PRIORITY`: what UVC webcams start in.
const V4L2_EXPOSURE_APERTURE_PRIORITY: i64 = 3;

fn format(frame_format: FrameFormat, width: u32, height: u32, fps: u32) -> NokhwaFormat {
    NokhwaFormat {
        frame_format,
        width,
        height,
        frame_rate: fps,
    }
}

fn range(min: i64, max: i64, value: i64) -> ControlValueDescription {
    ControlValueDescription::IntegerRange {
        min,
        max,
        value,
        step: 1,
        default: value,
    }
}

/// How a fake camera treats what it is told.
#[derive(Debug, Clone, Default)]
struct Quirks {
    /// Its automatic exposure ignores being switched off (V4L2: `auto_exposure` reads back
    /// aperture priority; Media Foundation: the Automatic flag stays).
    refuses_manual: bool,
    /// It clamps exposure to this raw value, below the range it advertises.
    clamps_exposure_to: Option<i64>,
}

/// The state of a fake camera, shared with the test.
#[derive(Default)]
struct Shared {
    /// `frame()` blocks while this is set (a hung camera).
    hang: AtomicBool,
    opens: AtomicUsize,
    /// Frames `frame()` returned, across opens.
    dequeued: AtomicUsize,
    /// Every control set, as (control, value), across opens.
    sets: StdMutex<Vec<(KnownCameraControl, ControlValueSetter)>>,
}

/// A camera that behaves like one of nokhwa's backends: V4L2's separate mode controls and
/// `INACTIVE` flag, or Media Foundation's Automatic/Manual flag, which setting a value
/// keeps.
struct FakeDevice {
    backend: ApiBackend,
    formats: Vec<NokhwaFormat>,
    format: Option<NokhwaFormat>,
    controls: Vec<CameraControl>,
    quirks: Quirks,
    shared: Arc<Shared>,
    streaming: bool,
    frame_interval: Duration,
}

impl FakeDevice {
    fn v4l2(quirks: Quirks, shared: Arc<Shared>) -> Self {
        let control = |id, name: &str, description, active| {
            CameraControl::new(id, name.to_string(), description, vec![], active)
        };
        Self {
            backend: ApiBackend::Video4Linux,
            formats: vec![
                format(FrameFormat::MJPEG, 1920, 1080, 30),
                format(FrameFormat::YUYV, 640, 480, 30),
                format(FrameFormat::YUYV, 16, 8, 30),
                format(FrameFormat::YUYV, 16, 8, 60),
            ],
            format: None,
            controls: vec![
                control(
                    AUTO_EXPOSURE,
                    "Auto Exposure",
                    range(0, 3, V4L2_EXPOSURE_APERTURE_PRIORITY),
                    true,
                ),
                control(
                    EXPOSURE_ABSOLUTE,
                    "Exposure Time, Absolute",
                    range(3, 2047, 156),
                    false,
                ),
                control(
                    AUTOGAIN,
                    "Gain, Automatic",
                    ControlValueDescription::Boolean {
                        value: true,
                        default: true,
                    },
                    true,
                ),
                control(KnownCameraControl::Gain, "Gain", range(0, 255, 64), true),
            ],
            quirks,
            shared,
            streaming: false,
            frame_interval: Duration::from_millis(5),
        }
    }

    fn media_foundation(quirks: Quirks, shared: Arc<Shared>) -> Self {
        let control = |id, value, min, max| {
            CameraControl::new(
                id,
                format!("{id}"),
                ControlValueDescription::IntegerRange {
                    min,
                    max,
                    value,
                    step: 1,
                    default: value,
                },
                vec![KnownCameraControlFlag::Automatic],
                true,
            )
        };
        Self {
            backend: ApiBackend::MediaFoundation,
            formats: vec![format(FrameFormat::YUYV, 16, 8, 30)],
            controls: vec![
                control(KnownCameraControl::Exposure, -5, -13, -1),
                control(KnownCameraControl::Gain, 0, 0, 100),
            ],
            ..Self::v4l2(quirks, shared)
        }
    }

    fn find(&mut self, id: KnownCameraControl) -> Option<&mut CameraControl> {
        self.controls.iter_mut().find(|c| c.control() == id)
    }
}

fn with_value(control: &CameraControl, value: &ControlValueSetter) -> ControlValueDescription {
    match (control.description().clone(), value) {
        (
            ControlValueDescription::IntegerRange {
                min,
                max,
                step,
                default,
                ..
            },
            ControlValueSetter::Integer(v),
        ) => ControlValueDescription::IntegerRange {
            min,
            max,
            value: *v,
            step,
            default,
        },
        (ControlValueDescription::Boolean { default, .. }, ControlValueSetter::Boolean(b)) => {
            ControlValueDescription::Boolean { value: *b, default }
        }
        (description, value) => panic!("the fake cannot set {description:?} to {value:?}"),
    }
}

impl Device for FakeDevice {
    fn backend(&self) -> ApiBackend {
        self.backend
    }

    fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError> {
        Ok(self.formats.clone())
    }

    fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError> {
        self.format = Some(format);
        Ok(format)
    }

    fn control(&self, id: KnownCameraControl) -> Result<CameraControl, NokhwaError> {
        let mut control = self
            .controls
            .iter()
            .find(|c| c.control() == id)
            .cloned()
            .ok_or_else(|| NokhwaError::GetPropertyError {
                property: id.to_string(),
                error: "not found/not supported".to_string(),
            })?;
        if self.backend == ApiBackend::Video4Linux && id == EXPOSURE_ABSOLUTE {
            // V4L2 marks the manual exposure inactive while an automatic mode is on.
            let auto = self.controls.iter().find(|c| c.control() == AUTO_EXPOSURE);
            let manual =
                auto.map(|c| c.value()) == Some(ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL));
            control.set_active(manual);
        }
        Ok(control)
    }

    fn set_control(
        &mut self,
        id: KnownCameraControl,
        value: ControlValueSetter,
    ) -> Result<(), NokhwaError> {
        lock(&self.shared.sets).push((id, value.clone()));
        let quirks = self.quirks.clone();
        let backend = self.backend;
        let control = self.find(id).ok_or_else(|| NokhwaError::SetPropertyError {
            property: id.to_string(),
            value: value.to_string(),
            error: "not found".to_string(),
        })?;
        let stored = match (&value, id) {
            (ControlValueSetter::Integer(_), AUTO_EXPOSURE) if quirks.refuses_manual => {
                ControlValueSetter::Integer(V4L2_EXPOSURE_APERTURE_PRIORITY)
            }
            (ControlValueSetter::Integer(v), EXPOSURE_ABSOLUTE) => ControlValueSetter::Integer(
                quirks.clamps_exposure_to.map_or(*v, |max| (*v).min(max)),
            ),
            _ => value.clone(),
        };
        let description = with_value(control, &stored);
        // Media Foundation through nokhwa keeps the control's current mode flag; a camera
        // that does not refuse manual mode is taken as one left in manual already.
        let flags = match backend {
            ApiBackend::MediaFoundation if quirks.refuses_manual => {
                vec![KnownCameraControlFlag::Automatic]
            }
            ApiBackend::MediaFoundation => vec![KnownCameraControlFlag::Manual],
            _ => vec![],
        };
        let active = control.active();
        *control = CameraControl::new(id, control.name().to_string(), description, flags, active);
        Ok(())
    }

    fn open_stream(&mut self) -> Result<(), NokhwaError> {
        self.streaming = true;
        Ok(())
    }

    fn frame(&mut self) -> Result<Buffer, NokhwaError> {
        assert!(self.streaming, "frame() before open_stream()");
        while self.shared.hang.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(self.frame_interval);
        self.shared.dequeued.fetch_add(1, Ordering::SeqCst);
        let format = self.format.expect("a format was set");
        let (width, height) = (format.width, format.height);
        // YUYV with luma x + 16 y, chroma 0x80.
        let data: Vec<u8> = (0..height)
            .flat_map(|y| (0..width).flat_map(move |x| [(x + 16 * y) as u8, 0x80]))
            .collect();
        Ok(Buffer::new(
            Resolution::new(width, height),
            &data,
            format.frame_format,
        ))
    }
}

fn plan() -> Plan {
    Plan {
        size: None,
        frame_rate: None,
        format: None,
        exposure_us: 10_000,
        gain: 1.0,
        gain_map: None,
    }
}

fn set_values(shared: &Shared, id: KnownCameraControl) -> Vec<ControlValueSetter> {
    lock(&shared.sets)
        .iter()
        .filter(|(c, _)| *c == id)
        .map(|(_, v)| v.clone())
        .collect()
}

#[test]
fn a_working_v4l2_camera_is_switched_to_manual_and_verified() {
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::v4l2(Quirks::default(), Arc::clone(&shared));
    let plan = Plan {
        size: Some((16, 8)),
        ..plan()
    };
    let configured = configure(&mut device, "cam", &plan).unwrap();
    assert_eq!(configured.format, format(FrameFormat::YUYV, 16, 8, 60));
    assert_eq!(configured.exposure_us, 10_000);
    assert_eq!(configured.gain, 1.0);
    assert!(device.streaming);
    assert_eq!(
        set_values(&shared, AUTO_EXPOSURE),
        [ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL)]
    );
    assert_eq!(
        set_values(&shared, EXPOSURE_ABSOLUTE),
        [ControlValueSetter::Integer(100)]
    );
    assert_eq!(
        set_values(&shared, AUTOGAIN),
        [ControlValueSetter::Boolean(false)]
    );
    // Unity gain without a mapping is the control's minimum.
    assert_eq!(
        set_values(&shared, KnownCameraControl::Gain),
        [ControlValueSetter::Integer(0)]
    );
    // A later exposure change rounds to the control's 100 µs units and reads back.
    assert_eq!(apply_exposure(&mut device, "cam", 2_449).unwrap(), 2_400);
}

#[test]
fn a_v4l2_camera_that_keeps_auto_exposure_is_refused_naming_the_control_and_values() {
    let shared = Arc::new(Shared::default());
    let quirks = Quirks {
        refuses_manual: true,
        ..Quirks::default()
    };
    let mut device = FakeDevice::v4l2(quirks, Arc::clone(&shared));
    let err = configure(&mut device, "nokhwa:0 (C920)", &plan()).unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::ControlStaysAutomatic { camera, control, requested, read }
            if camera == "nokhwa:0 (C920)" && *control == "auto_exposure"
                && requested == "1 (manual)" && read == "3"),
        "{err:?}"
    );
    assert!(
        err.to_string().starts_with(
            "nokhwa camera nokhwa:0 (C920): auto_exposure was set to 1 (manual) but reads back 3"
        ),
        "{err}"
    );
    // Never streamed, never set an exposure it could not verify.
    assert!(!device.streaming);
    assert!(set_values(&shared, EXPOSURE_ABSOLUTE).is_empty());
}

#[test]
fn an_exposure_left_inactive_by_an_automatic_mode_is_refused() {
    // A camera without a mode control nokhwa can reach, whose exposure stays inactive.
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::v4l2(Quirks::default(), shared);
    device.controls.retain(|c| c.control() != AUTO_EXPOSURE);
    let err = apply_exposure(&mut device, "cam", 10_000).unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::ControlStaysAutomatic { control, read, .. }
            if *control == "exposure_time_absolute" && read.starts_with("inactive")),
        "{err:?}"
    );
    assert!(err.to_string().contains("100 ×100 µs (manual)"), "{err}");
}

#[test]
fn a_media_foundation_camera_that_stays_automatic_is_refused() {
    let shared = Arc::new(Shared::default());
    let quirks = Quirks {
        refuses_manual: true,
        ..Quirks::default()
    };
    let mut device = FakeDevice::media_foundation(quirks, Arc::clone(&shared));
    let err = configure(&mut device, "nokhwa:1 (Brio)", &plan()).unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::ControlStaysAutomatic { control, requested, read, .. }
            if *control == "exposure" && requested == "-7 log2 s (manual)"
                && read == "automatic mode"),
        "{err:?}"
    );
    // It was tried (nokhwa can only set the value there), and the stream never started.
    assert_eq!(
        set_values(&shared, KnownCameraControl::Exposure),
        [ControlValueSetter::Integer(-7)]
    );
    assert!(!device.streaming);
}

#[test]
fn a_media_foundation_camera_in_manual_mode_uses_powers_of_two_of_a_second() {
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::media_foundation(Quirks::default(), shared);
    let configured = configure(&mut device, "cam", &plan()).unwrap();
    // 10 ms is nearest to 2^-7 s.
    assert_eq!(configured.exposure_us, 7_813);
    assert_eq!(
        apply_exposure(&mut device, "cam", 500_000).unwrap(),
        500_000
    );
    // Below its range (2^-13 s ≈ 122 µs) before anything is written.
    let err = apply_exposure(&mut device, "cam", 30).unwrap_err();
    assert!(
        matches!(
            &err,
            NokhwaCameraError::ControlOutOfRange {
                asked: -15,
                min: -13,
                max: -1,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(matches!(
        apply_exposure(&mut device, "cam", 0).unwrap_err(),
        NokhwaCameraError::ExposureUnrepresentable { exposure_us: 0, .. }
    ));
}

#[test]
fn a_camera_that_clamps_the_exposure_is_refused_with_both_values() {
    let shared = Arc::new(Shared::default());
    let quirks = Quirks {
        clamps_exposure_to: Some(333),
        ..Quirks::default()
    };
    let mut device = FakeDevice::v4l2(quirks, shared);
    configure(&mut device, "cam", &plan()).unwrap();
    assert_eq!(apply_exposure(&mut device, "cam", 33_300).unwrap(), 33_300);
    let err = apply_exposure(&mut device, "cam", 100_000).unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::ControlMismatch { camera, control, asked: 1000, read: 333, .. }
            if camera == "cam" && *control == "exposure_time_absolute"),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "nokhwa camera cam: exposure_time_absolute was set to 1000 ×100 µs but reads back \
         333 ×100 µs; refusing a camera that does not use the settings asked"
    );
}

#[test]
fn gains_need_a_mapping_and_are_read_back_through_it() {
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::v4l2(Quirks::default(), Arc::clone(&shared));
    configure(&mut device, "cam", &plan()).unwrap();
    let err = apply_gain(&mut device, "cam", 2.0, None).unwrap_err();
    assert!(matches!(err, NokhwaCameraError::GainUnmapped { gain, .. } if gain == 2.0));
    let map = GainMap {
        raw_at_unity: 16,
        raw_per_unit: 16.0,
    };
    assert_eq!(
        apply_gain(&mut device, "cam", 2.5, Some(&map)).unwrap(),
        2.5
    );
    assert_eq!(
        set_values(&shared, KnownCameraControl::Gain).last(),
        Some(&ControlValueSetter::Integer(40))
    );
    let err = apply_gain(&mut device, "cam", 20.0, Some(&map)).unwrap_err();
    assert!(
        matches!(
            &err,
            NokhwaCameraError::ControlOutOfRange {
                control: "gain",
                asked: 320,
                max: 255,
                ..
            }
        ),
        "{err:?}"
    );
    // A camera without a gain control has unity gain only.
    device
        .controls
        .retain(|c| c.control() != KnownCameraControl::Gain);
    assert_eq!(apply_gain(&mut device, "cam", 1.0, None).unwrap(), 1.0);
    assert!(matches!(
        apply_gain(&mut device, "cam", 1.5, Some(&map)).unwrap_err(),
        NokhwaCameraError::ControlMissing {
            control: "gain",
            ..
        }
    ));
}

#[test]
fn a_backend_without_manual_exposure_is_refused_at_open() {
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::v4l2(Quirks::default(), shared);
    device.backend = ApiBackend::AVFoundation;
    let err = configure(&mut device, "nokhwa:0 (FaceTime HD Camera)", &plan()).unwrap_err();
    assert_eq!(
        err.to_string(),
        "nokhwa camera nokhwa:0 (FaceTime HD Camera) (AVFoundation) has no exposure control: \
         nokhwa offers no manual exposure time on this backend"
    );
    assert!(!device.streaming);
}

#[test]
fn the_format_is_the_least_processed_one_at_the_requested_size() {
    let offered = [
        format(FrameFormat::MJPEG, 1920, 1080, 30),
        format(FrameFormat::MJPEG, 1280, 720, 60),
        format(FrameFormat::YUYV, 1280, 720, 10),
        format(FrameFormat::YUYV, 640, 480, 30),
        format(FrameFormat::YUYV, 640, 480, 15),
        format(FrameFormat::NV12, 1920, 1080, 30),
        format(FrameFormat::RAWRGB, 640, 480, 30),
    ];
    assert_eq!(
        choose_format(&offered, Some((1280, 720)), None),
        Some(format(FrameFormat::YUYV, 1280, 720, 10))
    );
    assert_eq!(
        choose_format(&offered, Some((1920, 1080)), None),
        Some(format(FrameFormat::NV12, 1920, 1080, 30))
    );
    // Without a size: the most preferred format, at its largest size and fastest rate.
    assert_eq!(
        choose_format(&offered, None, None),
        Some(format(FrameFormat::YUYV, 1280, 720, 10))
    );
    assert_eq!(
        choose_format(&offered, Some((640, 480)), Some(15)),
        Some(format(FrameFormat::YUYV, 640, 480, 15))
    );
    assert_eq!(
        choose_format(&offered, Some((1280, 720)), Some(60)),
        Some(format(FrameFormat::MJPEG, 1280, 720, 60))
    );
    assert_eq!(choose_format(&offered, Some((800, 600)), None), None);
    assert_eq!(choose_format(&[], None, None), None);
}

#[test]
fn no_format_at_the_size_names_what_is_offered() {
    let shared = Arc::new(Shared::default());
    let mut device = FakeDevice::v4l2(Quirks::default(), shared);
    let plan = Plan {
        size: Some((800, 600)),
        ..plan()
    };
    let err = configure(&mut device, "cam", &plan).unwrap_err();
    let message = err.to_string();
    assert!(
        message.starts_with(
            "nokhwa camera cam offers no format at 800×600 (offered: MJPEG 1920×1080 @ 30 fps, "
        ),
        "{message}"
    );
}

#[test]
fn every_format_converts_to_16_bit_samples_with_the_ceiling_at_full_scale() {
    let gray = format(FrameFormat::GRAY, 3, 2, 30);
    assert_eq!(
        convert(&gray, &[0, 1, 128, 254, 255, 7]).unwrap(),
        [0, 256, 0x8000, 254 << 8, 0xffff, 7 << 8]
    );
    let yuyv = format(FrameFormat::YUYV, 2, 1, 30);
    assert_eq!(
        convert(&yuyv, &[10, 99, 255, 98]).unwrap(),
        [10 << 8, 0xffff]
    );
    // NV12: the 2×2 luma plane, then one interleaved chroma pair.
    let nv12 = format(FrameFormat::NV12, 2, 2, 30);
    assert_eq!(
        convert(&nv12, &[1, 2, 3, 4, 0x80, 0x80]).unwrap(),
        [1 << 8, 2 << 8, 3 << 8, 4 << 8]
    );
    let rgb = format(FrameFormat::RAWRGB, 2, 1, 30);
    assert_eq!(
        convert(&rgb, &[1, 2, 3, 4, 5, 255]).unwrap(),
        [1 << 8, 2 << 8, 3 << 8, 4 << 8, 5 << 8, 0xffff]
    );
    assert_eq!(rgb.channels(), 3);
    let bgr = format(FrameFormat::RAWBGR, 2, 1, 30);
    assert_eq!(
        convert(&bgr, &[1, 2, 3, 4, 5, 255]).unwrap(),
        [3 << 8, 2 << 8, 1 << 8, 0xffff, 5 << 8, 4 << 8]
    );
    let err = convert(&yuyv, &[1, 2, 3]).unwrap_err();
    assert_eq!(err, "the buffer holds 3 bytes, the image needs 4");
}

/// A 16×8 4:2:2 JPEG (quality 100) whose luma is `16 + 12 x + 2 y`.
const TEST_JPEG: &[u8] = include_bytes!("gradient_16x8.jpg");

fn jpeg_without_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
    // Segments up to the scan: marker, then a big-endian length that counts itself.
    let mut out = jpeg[..2].to_vec();
    let mut at = 2;
    loop {
        let marker = jpeg[at + 1];
        let length = u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]) as usize;
        if marker == 0xda {
            out.extend_from_slice(&jpeg[at..]);
            return out;
        }
        if marker != 0xc4 {
            out.extend_from_slice(&jpeg[at..at + 2 + length]);
        }
        at += 2 + length;
    }
}

#[test]
fn mjpeg_frames_convert_to_their_luma_even_without_huffman_tables() {
    let mjpeg = format(FrameFormat::MJPEG, 16, 8, 30);
    let stripped = jpeg_without_huffman_tables(TEST_JPEG);
    assert!(has_huffman_tables(TEST_JPEG));
    assert!(!has_huffman_tables(&stripped));
    assert!(!has_huffman_tables(&TEST_JPEG[..40]));
    for data in [TEST_JPEG, &stripped[..]] {
        let samples = convert(&mjpeg, data).unwrap();
        assert_eq!(samples.len(), 16 * 8);
        for (i, &sample) in samples.iter().enumerate() {
            let (x, y) = (i as i32 % 16, i as i32 / 16);
            let expected = (16 + 12 * x + 2 * y) << 8;
            // Quality 100 JPEG: within two 8-bit levels.
            assert!(
                (sample as i32 - expected).abs() <= 2 << 8,
                "({x}, {y}): {sample} vs {expected}"
            );
        }
    }
    let err = convert(&format(FrameFormat::MJPEG, 32, 8, 30), TEST_JPEG).unwrap_err();
    assert_eq!(err, "an MJPEG frame of 16×8 in a 32×8 stream");
    assert!(convert(&mjpeg, &TEST_JPEG[..100]).is_err());
}

fn info(index: u32, name: &str, usable: bool) -> NokhwaCameraInfo {
    NokhwaCameraInfo {
        index: CameraIndex::Index(index),
        name: name.to_string(),
        description: format!("Video4Linux Device @ /dev/video{index}"),
        formats: if usable {
            Ok(vec![format(FrameFormat::YUYV, 640, 480, 30)])
        } else {
            Err("Failed to Fufill".to_string())
        },
    }
}

fn cameras() -> Vec<NokhwaCameraInfo> {
    vec![
        info(0, "HD Pro Webcam C920", true),
        info(1, "HD Pro Webcam C920", false),
        info(2, "Logitech BRIO", true),
        info(3, "Logitech BRIO", false),
    ]
}

#[test]
fn selectors_parse_from_the_command_line() {
    assert_eq!(
        NokhwaSelector::from_spec("nokhwa:0"),
        Some(NokhwaSelector::Index(0))
    );
    assert_eq!(
        NokhwaSelector::from_spec("nokhwa:\"Logitech BRIO\""),
        Some(NokhwaSelector::Name("Logitech BRIO".to_string()))
    );
    assert_eq!(
        NokhwaSelector::from_spec("nokhwa:C920"),
        Some(NokhwaSelector::Name("C920".to_string()))
    );
    assert_eq!(NokhwaSelector::from_spec("/dev/video0"), None);
    assert_eq!(NokhwaSelector::from_spec("C920"), None);
    assert_eq!(NokhwaSelector::Index(3).to_string(), "nokhwa:3");
    assert_eq!(
        NokhwaSelector::Name("BRIO".to_string()).to_string(),
        "nokhwa:\"BRIO\""
    );
}

#[test]
fn a_name_selects_the_one_usable_camera_of_that_name() {
    let cameras = cameras();
    let name = |n: &str| NokhwaSelector::Name(n.to_string());
    assert_eq!(
        resolve(&name("c920"), &cameras).unwrap().index,
        CameraIndex::Index(0)
    );
    assert_eq!(
        resolve(&name("BRIO"), &cameras).unwrap().index,
        CameraIndex::Index(2)
    );
    assert_eq!(
        resolve(&NokhwaSelector::Index(3), &cameras).unwrap().index,
        CameraIndex::Index(3)
    );
    // The only camera of that name is taken even without formats (opening it says why).
    let only = resolve(&name("webcam c9"), &cameras[1..2]).unwrap();
    assert_eq!(only.index, CameraIndex::Index(1));
    let err = resolve(
        &name("brio"),
        &[cameras[3].clone(), info(5, "Logitech BRIO", false)],
    )
    .unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::Ambiguous { .. }),
        "{err:?}"
    );
    let err = resolve(
        &name("logitech"),
        &[cameras[2].clone(), info(4, "Logitech C270", true)],
    )
    .unwrap_err();
    assert!(
        matches!(&err, NokhwaCameraError::Ambiguous { matches, .. } if matches.len() == 2),
        "{err:?}"
    );
}

#[test]
fn a_selector_matching_nothing_lists_the_cameras_that_exist() {
    let err = resolve(&NokhwaSelector::Index(7), &cameras()).unwrap_err();
    let message = err.to_string();
    assert!(
        message.starts_with("no nokhwa camera matches nokhwa:7; cameras that exist: "),
        "{message}"
    );
    assert!(
        message.contains("nokhwa:0 (HD Pro Webcam C920)"),
        "{message}"
    );
    assert!(
        message.contains("nokhwa:3 (Logitech BRIO, no formats)"),
        "{message}"
    );
    let err = resolve(&NokhwaSelector::Name("Basler".to_string()), &[]).unwrap_err();
    assert_eq!(
        err.to_string(),
        "no nokhwa camera matches nokhwa:\"Basler\"; nokhwa finds no cameras on this machine"
    );
}

#[cfg(all(target_os = "linux", feature = "v4l2"))]
#[test]
fn the_v4l2_control_ids_are_those_of_the_kernel_headers() {
    use v4l::v4l_sys;
    assert_eq!(
        V4L2_CID_EXPOSURE_AUTO,
        v4l_sys::V4L2_CID_EXPOSURE_AUTO as u128
    );
    assert_eq!(
        V4L2_CID_EXPOSURE_ABSOLUTE,
        v4l_sys::V4L2_CID_EXPOSURE_ABSOLUTE as u128
    );
    assert_eq!(V4L2_CID_AUTOGAIN, v4l_sys::V4L2_CID_AUTOGAIN as u128);
    assert_eq!(
        V4L2_EXPOSURE_MANUAL,
        v4l_sys::v4l2_exposure_auto_type_V4L2_EXPOSURE_MANUAL as i64
    );
}

#[test]
fn the_capture_timeout_covers_slow_frame_rates_and_long_exposures() {
    assert_eq!(capture_timeout(None, 30, 10_000), Duration::from_secs(2));
    assert_eq!(capture_timeout(None, 1, 10_000), Duration::from_secs(3));
    assert_eq!(capture_timeout(None, 0, 10_000), Duration::from_secs(2));
    assert_eq!(
        capture_timeout(None, 30, 1_500_000),
        Duration::from_millis(4_500)
    );
    let configured = Some(Duration::from_millis(700));
    assert_eq!(
        capture_timeout(configured, 1, 1_500_000),
        Duration::from_millis(700)
    );
}

#[tokio::test]
async fn opening_a_camera_that_does_not_exist_lists_those_that_do() {
    let listed = tokio::task::spawn_blocking(list).await.unwrap().unwrap();
    let missing = NokhwaSelector::Index(9_999);
    let err = NokhwaCamera::open(&missing, NokhwaOptions::default())
        .await
        .err()
        .expect("no camera 9999");
    let message = HardwareError::from(err).to_string();
    assert!(
        message.starts_with("no nokhwa camera matches nokhwa:9999; "),
        "{message}"
    );
    if listed.is_empty() {
        assert!(
            message.ends_with("nokhwa finds no cameras on this machine"),
            "{message}"
        );
    } else {
        assert!(message.contains(&listed[0].label()), "{message}");
    }
}

fn fake_opener(shared: &Arc<Shared>, quirks: Quirks) -> Opener {
    let shared = Arc::clone(shared);
    Arc::new(move || {
        shared.opens.fetch_add(1, Ordering::SeqCst);
        Ok(Box::new(FakeDevice::v4l2(quirks.clone(), Arc::clone(&shared))) as Box<dyn Device>)
    })
}

fn fast_options() -> NokhwaOptions {
    NokhwaOptions {
        size: Some((16, 8)),
        capture_timeout: Some(Duration::from_millis(300)),
        reopen_timeout: Duration::from_secs(2),
        ..NokhwaOptions::default()
    }
}

#[tokio::test]
async fn frames_come_converted_with_the_settings_read_back() {
    let shared = Arc::new(Shared::default());
    let camera = NokhwaCamera::open_with(
        "nokhwa:0 (fake)".to_string(),
        fake_opener(&shared, Quirks::default()),
        fast_options(),
    )
    .await
    .unwrap();
    assert_eq!(camera.resolution(), (16, 8));
    assert!(
        camera.describe().contains("YUYV 16×8 @ 60 fps"),
        "{}",
        camera.describe()
    );
    assert_eq!(camera.set_exposure_us(20_040).await.unwrap(), 20_000);
    let first = camera.capture().await.unwrap();
    let second = camera.capture().await.unwrap();
    assert_eq!(
        (first.channels, first.exposure_us, first.gain),
        (1, 20_000, 1.0)
    );
    assert_eq!(first.sample(3, 2, 0), (3 + 16 * 2) << 8);
    assert!(second.sequence > first.sequence);
}

#[tokio::test]
async fn frames_are_dequeued_between_captures_so_a_capture_never_gets_a_stale_one() {
    let shared = Arc::new(Shared::default());
    let camera = NokhwaCamera::open_with(
        "nokhwa:0 (fake)".to_string(),
        fake_opener(&shared, Quirks::default()),
        fast_options(),
    )
    .await
    .unwrap();
    let first = camera.capture().await.unwrap();
    // Nobody captures meanwhile, yet the camera's thread keeps taking frames off the device.
    while shared.dequeued.load(Ordering::SeqCst) < first.sequence as usize + 10 {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let dequeued_before = shared.dequeued.load(Ordering::SeqCst) as u64;
    let second = camera.capture().await.unwrap();
    // Frame k is the (k+1)-th dequeued: this one was dequeued after the request.
    assert!(
        second.sequence >= dequeued_before,
        "frame {} is older than the request (after frame {})",
        second.sequence,
        dequeued_before - 1
    );
}

#[tokio::test]
async fn a_camera_refusing_manual_exposure_is_not_opened() {
    let shared = Arc::new(Shared::default());
    let quirks = Quirks {
        refuses_manual: true,
        ..Quirks::default()
    };
    let err = NokhwaCamera::open_with(
        "nokhwa:0 (fake)".to_string(),
        fake_opener(&shared, quirks),
        fast_options(),
    )
    .await
    .err()
    .expect("refused");
    assert!(
        matches!(err, NokhwaCameraError::ControlStaysAutomatic { .. }),
        "{err:?}"
    );
    let hardware = HardwareError::from(err);
    assert!(hardware.to_string().contains("auto_exposure"), "{hardware}");
}

#[tokio::test]
async fn a_hung_camera_times_out_and_is_reopened_with_its_settings() {
    let shared = Arc::new(Shared::default());
    let camera = NokhwaCamera::open_with(
        "nokhwa:0 (fake)".to_string(),
        fake_opener(&shared, Quirks::default()),
        fast_options(),
    )
    .await
    .unwrap();
    camera.set_exposure_us(5_000).await.unwrap();
    let before = camera.capture().await.unwrap();
    shared.hang.store(true, Ordering::SeqCst);
    let err = camera.capture().await.unwrap_err();
    assert!(
        matches!(&err, HardwareError::CameraTimeout { device, waited }
            if device == "nokhwa:0 (fake)" && *waited == Duration::from_millis(300)),
        "{err:?}"
    );
    assert_eq!(shared.opens.load(Ordering::SeqCst), 1);
    shared.hang.store(false, Ordering::SeqCst);
    let after = camera.capture().await.unwrap();
    assert_eq!(shared.opens.load(Ordering::SeqCst), 2);
    assert!(
        after.sequence > before.sequence,
        "{} vs {}",
        after.sequence,
        before.sequence
    );
    assert_eq!(after.exposure_us, 5_000);
    // The re-opened camera was put back in manual mode with the exposure last set.
    let exposures = set_values(&shared, EXPOSURE_ABSOLUTE);
    assert_eq!(exposures.last(), Some(&ControlValueSetter::Integer(50)));
    assert_eq!(set_values(&shared, AUTO_EXPOSURE).len(), 2);
    camera.reopen().await.unwrap();
    assert_eq!(shared.opens.load(Ordering::SeqCst), 3);
    assert_eq!(camera.capture().await.unwrap().exposure_us, 5_000);
}
