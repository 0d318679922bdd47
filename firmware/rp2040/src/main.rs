//! Rig controller firmware for the Raspberry Pi Pico (RP2040).
//!
//! The host link is USB CDC-ACM serial whose USB serial number is the RP2040's flash unique
//! id in hexadecimal, so `rig … --port usb:E6614103E7xxxxxx` finds the board whatever
//! `/dev/ttyACM*` it gets; `Hello` reports the same id as the board serial. Everything above
//! the peripherals is `firmware-core` (the code CI runs under QEMU on the LM3S6965 build).
//!
//! Pins (docs/hardware.md has the wiring): SPI0 SCK GP2 and TX GP3 to the TLC5947 chain,
//! XLAT GP5, BLANK GP6 (pulled up on the board: dark in reset); TMC2209 STEP GP10, DIR GP11,
//! EN GP12 (active low), DIAG GP13 (stall, high); index sensor GP14 (high while the flag is in
//! the slot); fault input GP15 (e-stop or over-temperature switch, high = fault); camera trigger
//! GP16; the Pico's LED GP25 shows the host link.
//!
//! Timing: SysTick interrupts at 20 kHz tick the step generator (STEP and DIR written in the
//! handler, the index sensor sampled there); embassy's time driver (the RP2040 TIMER) gives
//! the controller its microsecond clock. The watchdog resets the chip if the main loop stops
//! for 250 ms; its scratch registers keep the boot counter across resets.
#![no_std]
#![no_main]

use core::cell::RefCell;
use core::fmt::Write as _;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::exception;
use critical_section::Mutex;
use embassy_executor::Spawner;
use embassy_futures::join::join;
use embassy_futures::select::{Either, select};
use embassy_rp::bind_interrupts;
use embassy_rp::flash::{Blocking, Flash};
use embassy_rp::gpio::{Input, Level, Output, Pull};
use embassy_rp::peripherals::USB;
use embassy_rp::spi::{self, Spi};
use embassy_rp::usb::{Driver, InterruptHandler};
use embassy_rp::watchdog::Watchdog as RpWatchdog;
use embassy_time::{Duration, Instant, Timer};
use embassy_usb::class::cdc_acm::{CdcAcmClass, State};
use embassy_usb::{Builder, Config};
use firmware_core::{
    BootRecord, Firmware, Lines, SharedStepGenerator, StepGenerator, Tlc5947Chain, Watchdog,
};
use firmware_protocol::{ControllerConfig, Identity, MotionLimits};

bind_interrupts!(struct Irqs {
    USBCTRL_IRQ => InterruptHandler<USB>;
});

/// Core clock after embassy's default clock setup.
const SYSCLK_HZ: u32 = 125_000_000;
/// Step timer rate (steps up to half of it).
const TICK_HZ: u32 = 20_000;
/// The Pico's flash, for the unique-id command.
const FLASH_SIZE: usize = 2 * 1024 * 1024;
/// Four TLC5947s: 96 LEDs.
const CHIPS: usize = 4;
/// The main loop feeds the watchdog every iteration (well under a millisecond).
const WATCHDOG_TIMEOUT: Duration = Duration::from_millis(250);
/// A write the host does not take within this long is dropped (no program has the port
/// open): the loop must keep feeding the watchdog and watching the inputs.
const WRITE_TIMEOUT: Duration = Duration::from_millis(20);
/// How long one iteration waits for a USB packet before servicing the firmware anyway.
const POLL: Duration = Duration::from_micros(200);

/// The reference turntable (docs/hardware.md): a 1.8° motor at 16 microsteps behind a 6:1
/// belt reduction, 19 200 steps per revolution.
const LIMITS: MotionLimits = MotionLimits {
    steps_per_rev: 19_200,
    max_speed_steps_per_s: 6_400,
    accel_steps_per_s2: 12_800,
};

static GENERATOR: SharedStepGenerator =
    Mutex::new(RefCell::new(StepGenerator::new(LIMITS, TICK_HZ)));

/// STEP, DIR and the index sensor, owned by the SysTick handler.
static STEP_LINES: Mutex<RefCell<Option<(Output<'static>, Output<'static>, Input<'static>)>>> =
    Mutex::new(RefCell::new(None));

struct Wdt(RpWatchdog);

impl Watchdog for Wdt {
    fn feed(&mut self) {
        self.0.feed(WATCHDOG_TIMEOUT);
    }
}

/// The firmware version from Cargo.toml.
const fn version_digit(text: &str) -> u8 {
    let bytes = text.as_bytes();
    let (mut value, mut i) = (0u8, 0);
    while i < bytes.len() {
        value = value * 10 + (bytes[i] - b'0');
        i += 1;
    }
    value
}

/// A fixed-capacity string for the USB serial-number descriptor (no heap).
struct Hex16 {
    bytes: [u8; 16],
    len: usize,
}

impl core::fmt::Write for Hex16 {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for &b in s.as_bytes() {
            *self.bytes.get_mut(self.len).ok_or(core::fmt::Error)? = b;
            self.len += 1;
        }
        Ok(())
    }
}

impl Hex16 {
    /// The bytes as upper-case hex: the board's serial number as USB reports it.
    fn of(bytes: &[u8; 8]) -> Self {
        let mut text = Self {
            bytes: [0; 16],
            len: 0,
        };
        for byte in bytes {
            let _ = write!(text, "{byte:02X}");
        }
        text
    }
}

/// What the controller reports of itself: this firmware's version, the flash chip's unique
/// id as its serial, and how many times it has booted.
fn identity(uid: [u8; 8], boot_count: u32) -> Identity {
    Identity {
        firmware_version: [
            version_digit(env!("CARGO_PKG_VERSION_MAJOR")),
            version_digit(env!("CARGO_PKG_VERSION_MINOR")),
            version_digit(env!("CARGO_PKG_VERSION_PATCH")),
        ],
        build_id: 0,
        board_serial: uid,
        boot_count,
    }
}

/// Starts SysTick at [`TICK_HZ`]: its interrupt steps the motor (see `SysTick` below).
fn start_step_tick() {
    if let Some(mut core) = cortex_m::Peripherals::take() {
        core.SYST.set_clock_source(SystClkSource::Core);
        core.SYST.set_reload(SYSCLK_HZ / TICK_HZ - 1);
        core.SYST.clear_current();
        core.SYST.enable_interrupt();
        core.SYST.enable_counter();
    }
}

#[embassy_executor::main]
async fn main(_spawner: Spawner) {
    let p = embassy_rp::init(Default::default());

    // Dark and disabled before anything else: BLANK high, driver EN high.
    let blank = Output::new(p.PIN_6, Level::High);
    let enable_n = Output::new(p.PIN_12, Level::High);

    let mut watchdog = RpWatchdog::new(p.WATCHDOG);
    let mut record = BootRecord::from_words([
        watchdog.get_scratch(0),
        watchdog.get_scratch(1),
        watchdog.get_scratch(2),
    ]);
    let boot_count = record.count_boot();
    for (i, word) in record.words().into_iter().enumerate() {
        watchdog.set_scratch(i, word);
    }

    let mut uid = [0u8; 8];
    let mut flash = Flash::<_, Blocking, FLASH_SIZE>::new_blocking(p.FLASH);
    if flash.blocking_unique_id(&mut uid).is_err() {
        uid = [0; 8];
    }
    let identity = identity(uid, boot_count);
    let serial = Hex16::of(&uid);
    // Borrowed by the USB device like the descriptor buffers below: all live as long as main.
    let serial = core::str::from_utf8(&serial.bytes[..serial.len]).unwrap_or("0000000000000000");

    let mut spi_config = spi::Config::default();
    spi_config.frequency = 10_000_000;
    let spi = Spi::new_blocking_txonly(p.SPI0, p.PIN_2, p.PIN_3, spi_config);
    let Ok(leds) =
        Tlc5947Chain::<_, _, _, CHIPS>::new(spi, Output::new(p.PIN_5, Level::Low), blank)
    else {
        cortex_m::peripheral::SCB::sys_reset();
    };

    critical_section::with(|cs| {
        STEP_LINES.borrow(cs).replace(Some((
            Output::new(p.PIN_10, Level::Low),
            Output::new(p.PIN_11, Level::Low),
            Input::new(p.PIN_14, Pull::Down),
        )));
    });
    let lines = Lines {
        trigger: Output::new(p.PIN_16, Level::Low),
        enable_n,
        stall: Input::new(p.PIN_13, Pull::Down),
        driver_fault: Input::new(p.PIN_15, Pull::Down),
    };
    let config = ControllerConfig {
        led_count: (CHIPS * firmware_core::leds::CHANNELS_PER_CHIP) as u16,
        max_led_level: firmware_core::leds::MAX_LEVEL,
        steps_per_rev: LIMITS.steps_per_rev,
        max_speed_steps_per_s: LIMITS.max_speed_steps_per_s,
        accel_steps_per_s2: LIMITS.accel_steps_per_s2,
        identity,
        ..ControllerConfig::default()
    };
    watchdog.start(WATCHDOG_TIMEOUT);
    let mut firmware = Firmware::new(config, &GENERATOR, leds, lines, Wdt(watchdog));

    start_step_tick();

    let driver = Driver::new(p.USB, Irqs);
    // pid.codes test VID/PID; a rig built in numbers would register its own.
    let mut usb_config = Config::new(0x1209, 0x0001);
    usb_config.manufacturer = Some("mvps-rig");
    usb_config.product = Some("rig controller");
    usb_config.serial_number = Some(serial);
    usb_config.max_power = 100;
    let mut config_descriptor = [0u8; 256];
    let mut bos_descriptor = [0u8; 256];
    let mut control_buf = [0u8; 64];
    let mut state = State::new();
    let mut builder = Builder::new(
        driver,
        usb_config,
        &mut config_descriptor,
        &mut bos_descriptor,
        &mut [],
        &mut control_buf,
    );
    let mut class = CdcAcmClass::new(&mut builder, &mut state, 64);
    let mut usb = builder.build();
    let mut link_led = Output::new(p.PIN_25, Level::Low);

    let firmware_loop = async {
        let mut packet = [0u8; 64];
        let mut out = [0u8; 64];
        loop {
            let received = match select(class.read_packet(&mut packet), Timer::after(POLL)).await {
                Either::First(Ok(n)) => n,
                _ => 0,
            };
            firmware.service(Instant::now().as_micros(), &packet[..received]);
            if class.dtr() {
                link_led.set_high();
            } else {
                link_led.set_low();
            }
            let n = firmware.pop_output(&mut out);
            if n > 0 {
                // Lost when nobody listens, as on a UART; the host retransmits what it needs.
                let _ = select(class.write_packet(&out[..n]), Timer::after(WRITE_TIMEOUT)).await;
            }
        }
    };
    join(usb.run(), firmware_loop).await;
}

#[exception]
fn SysTick() {
    critical_section::with(|cs| {
        let mut lines = STEP_LINES.borrow_ref_mut(cs);
        let Some((step, dir, index)) = lines.as_mut() else {
            return;
        };
        let levels = GENERATOR.borrow_ref_mut(cs).tick(index.is_high());
        dir.set_level(Level::from(levels.forward));
        step.set_level(Level::from(levels.step));
    });
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // The watchdog restarts the chip; BLANK's pull-up keeps the LEDs dark meanwhile.
    cortex_m::peripheral::SCB::sys_reset()
}
