//! Rig controller firmware for the LM3S6965 (Cortex-M3) as QEMU's `lm3s6965evb` models it.
//!
//! This is the build CI runs (`sim/tests/firmware_qemu.rs`, `tests/firmware_scan.rs`): QEMU puts UART0 on a pseudo-terminal
//! and the host's real serial driver talks to this firmware through it. Everything above the
//! registers is `firmware-core`, the same code the RP2040 board runs.
//!
//! Real peripherals (QEMU models them): UART0 (the host link), UART1 (the output probe a
//! virtual camera renders from, [`firmware_core::probe`]), SSI0 (the TLC5947 chain's SCLK
//! and SIN; the bits go out on QEMU's SSI bus), GPIO port B (STEP, DIR, EN, XLAT, BLANK,
//! TRIGGER), SysTick (the step timer and the clock), the watchdog (resets the chip when the
//! main loop stops feeding it), SYSCTL (the MAC address in USER0/USER1 is the board serial).
//!
//! Emulated (the evaluation board has no motor, sensor or LED drivers): the turntable is a
//! step counter fed by the STEP pulses, and its index flag drives the index input
//! ([`firmware_core::EmulatedTurntable`]); the stall and driver-fault inputs read as inactive.
#![no_std]
#![no_main]

use core::cell::{Cell, RefCell};
use core::mem::MaybeUninit;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::{entry, exception};
use critical_section::Mutex;
use embedded_hal::digital::{ErrorType, InputPin, OutputPin};
use firmware_core::{
    BootRecord, EmulatedTurntable, Firmware, Lines, StepGenerator, StepLevels, Tlc5947Chain,
    Watchdog,
};
use firmware_protocol::{ControllerConfig, Identity, MotionLimits};

/// System clock after [`clock_init`]: 200 MHz PLL / 4.
const SYSCLK_HZ: u32 = 50_000_000;
/// Step timer rate: the step generator decides once per tick (steps up to half this).
const TICK_HZ: u32 = 20_000;
const US_PER_TICK: u64 = 1_000_000 / TICK_HZ as u64;
/// Watchdog period: the chip resets after two periods without a feed (the first raises the
/// watchdog interrupt). The main loop feeds it every few microseconds.
const WATCHDOG_PERIOD_MS: u32 = 250;
/// Four TLC5947s: 96 LEDs.
const CHIPS: usize = 4;

/// The emulated table: one revolution of 3200 steps (a 1.8° motor at 16 microsteps, direct
/// drive), the index flag 700 steps from power-on, 16 steps wide.
const STEPS_PER_REV: u32 = 3200;
const INDEX_AT_STEPS: u32 = 700;
const INDEX_WIDTH_STEPS: u32 = 16;

const SYSCTL: usize = 0x400F_E000;
const UART0: usize = 0x4000_C000;
const UART1: usize = 0x4000_D000;
const SSI0: usize = 0x4000_8000;
const GPIO_B: usize = 0x4000_5000;
/// On the evaluation board the SSI bus also reaches an OLED display (PD0 selects between it
/// and the SD card slot, PC7 is its data/command line): PD0 high and PC7 high (data) make it
/// take the chain's bits as pixels instead of commands.
const GPIO_C: usize = 0x4000_6000;
const GPIO_D: usize = 0x4000_7000;
const WATCHDOG0: usize = 0x4000_0000;

/// Port B pins.
const PIN_STEP: u8 = 0;
const PIN_DIR: u8 = 1;
const PIN_ENABLE_N: u8 = 2;
const PIN_XLAT: u8 = 3;
const PIN_BLANK: u8 = 4;
const PIN_TRIGGER: u8 = 5;

fn write_reg(address: usize, value: u32) {
    // SAFETY: addresses are this chip's memory-mapped peripheral registers.
    unsafe { core::ptr::write_volatile(address as *mut u32, value) }
}

fn read_reg(address: usize) -> u32 {
    // SAFETY: as for write_reg.
    unsafe { core::ptr::read_volatile(address as *const u32) }
}

static SHARED: firmware_core::SharedStepGenerator = Mutex::new(RefCell::new(StepGenerator::new(
    MotionLimits {
        steps_per_rev: STEPS_PER_REV,
        max_speed_steps_per_s: 4000,
        accel_steps_per_s2: 40_000,
    },
    TICK_HZ,
)));
static TABLE: Mutex<RefCell<Option<EmulatedTurntable>>> = Mutex::new(RefCell::new(None));
static TICKS: Mutex<Cell<u64>> = Mutex::new(Cell::new(0));

/// Survives resets: the startup code does not clear `.uninit`.
#[unsafe(link_section = ".uninit.BOOT")]
static mut BOOT_RECORD: MaybeUninit<BootRecord> = MaybeUninit::uninit();

/// One GPIO port B line.
struct PortB(u8);

impl ErrorType for PortB {
    type Error = core::convert::Infallible;
}

impl OutputPin for PortB {
    fn set_low(&mut self) -> Result<(), Self::Error> {
        // The data register's address bits 9:2 mask the pins a write touches.
        write_reg(GPIO_B + ((1usize << self.0) << 2), 0);
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Self::Error> {
        write_reg(GPIO_B + ((1usize << self.0) << 2), 1 << self.0);
        Ok(())
    }
}

/// An input with nothing wired to it (the evaluation board has no stepper driver).
struct Inactive;

impl ErrorType for Inactive {
    type Error = core::convert::Infallible;
}

impl InputPin for Inactive {
    fn is_high(&mut self) -> Result<bool, Self::Error> {
        Ok(false)
    }
    fn is_low(&mut self) -> Result<bool, Self::Error> {
        Ok(true)
    }
}

/// SSI0 as an SPI bus (Freescale SPI frame, mode 0, 8-bit).
struct Ssi0;

impl Ssi0 {
    const CR0: usize = SSI0;
    const CR1: usize = SSI0 + 0x004;
    const DR: usize = SSI0 + 0x008;
    const SR: usize = SSI0 + 0x00C;
    const CPSR: usize = SSI0 + 0x010;
    const SR_TNF: u32 = 1 << 1;
    const SR_RNE: u32 = 1 << 2;
    const SR_BSY: u32 = 1 << 4;

    fn init() -> Self {
        write_reg(Self::CR1, 0);
        // SCR 0, SPH 0, SPO 0, Freescale format, 8-bit data; 50 MHz / 10 = 5 MHz SCLK
        // (a TLC5947 takes up to 30 MHz).
        write_reg(Self::CR0, 0x07);
        write_reg(Self::CPSR, 10);
        write_reg(Self::CR1, 1 << 1);
        Self
    }

    fn drain_receive() {
        // Every byte sent clocks one in; the transmitter stalls when the receive FIFO is full.
        while read_reg(Self::SR) & Self::SR_RNE != 0 {
            let _ = read_reg(Self::DR);
        }
    }
}

impl embedded_hal::spi::ErrorType for Ssi0 {
    type Error = core::convert::Infallible;
}

impl embedded_hal::spi::SpiBus for Ssi0 {
    fn read(&mut self, words: &mut [u8]) -> Result<(), Self::Error> {
        words.fill(0);
        Ok(())
    }
    fn write(&mut self, words: &[u8]) -> Result<(), Self::Error> {
        for &word in words {
            while read_reg(Self::SR) & Self::SR_TNF == 0 {
                Self::drain_receive();
            }
            write_reg(Self::DR, word as u32);
            Self::drain_receive();
        }
        Ok(())
    }
    fn transfer(&mut self, _read: &mut [u8], write: &[u8]) -> Result<(), Self::Error> {
        self.write(write)
    }
    fn transfer_in_place(&mut self, words: &mut [u8]) -> Result<(), Self::Error> {
        self.write(words)
    }
    fn flush(&mut self) -> Result<(), Self::Error> {
        while read_reg(Self::SR) & Self::SR_BSY != 0 {
            Self::drain_receive();
        }
        Self::drain_receive();
        Ok(())
    }
}

/// The watchdog timer (WDT0).
struct Wdt0;

impl Wdt0 {
    const LOAD: usize = WATCHDOG0;
    const CTL: usize = WATCHDOG0 + 0x008;
    const ICR: usize = WATCHDOG0 + 0x00C;
    const LOCK: usize = WATCHDOG0 + 0xC00;
    const UNLOCK: u32 = 0x1ACC_E551;

    fn start() -> Self {
        write_reg(Self::LOCK, Self::UNLOCK);
        write_reg(Self::LOAD, SYSCLK_HZ / 1000 * WATCHDOG_PERIOD_MS);
        // INTEN starts the counter; RESEN resets the chip on the second time-out.
        write_reg(Self::CTL, 0b11);
        write_reg(Self::LOCK, 0);
        Self
    }
}

impl Watchdog for Wdt0 {
    fn feed(&mut self) {
        write_reg(Self::LOCK, Self::UNLOCK);
        // Clearing the interrupt reloads the counter.
        write_reg(Self::ICR, 1);
        write_reg(Self::LOCK, 0);
    }
}

/// A UART at 115 200 baud 8N1 with FIFOs (QEMU forwards bytes at once whatever the rate).
struct Uart(usize);

impl Uart {
    const DR: usize = 0x000;
    const FR: usize = 0x018;
    const IBRD: usize = 0x024;
    const FBRD: usize = 0x028;
    const LCRH: usize = 0x02C;
    const CTL: usize = 0x030;
    const FR_RXFE: u32 = 1 << 4;
    const FR_TXFF: u32 = 1 << 5;

    fn init(base: usize) -> Self {
        write_reg(base + Self::CTL, 0);
        // 50 MHz / (16 × 115 200) = 27.127: IBRD 27, FBRD round(0.127 × 64) = 8.
        write_reg(base + Self::IBRD, 27);
        write_reg(base + Self::FBRD, 8);
        write_reg(base + Self::LCRH, (0b11 << 5) | (1 << 4));
        write_reg(base + Self::CTL, (1 << 9) | (1 << 8) | 1);
        Self(base)
    }

    fn read_available(&mut self, buf: &mut [u8]) -> usize {
        let mut n = 0;
        while n < buf.len() && read_reg(self.0 + Self::FR) & Self::FR_RXFE == 0 {
            buf[n] = read_reg(self.0 + Self::DR) as u8;
            n += 1;
        }
        n
    }

    fn write_some(&mut self, bytes: &[u8]) -> usize {
        let mut n = 0;
        while n < bytes.len() && read_reg(self.0 + Self::FR) & Self::FR_TXFF == 0 {
            write_reg(self.0 + Self::DR, bytes[n] as u32);
            n += 1;
        }
        n
    }
}

/// The output probe on UART1 ([`firmware_core::probe`]): what a camera would see of this
/// board, reported when an output changes, every [`PROBE_MOVING_US`] while the table turns
/// and every [`PROBE_HEARTBEAT_US`] otherwise (so a camera that starts late learns the state).
struct Probe {
    uart: Uart,
    table_steps: i64,
    trigger: bool,
    blanked: bool,
    levels: [u16; CHIPS * firmware_core::leds::CHANNELS_PER_CHIP],
    sent_at_us: Option<u64>,
}

const PROBE_MOVING_US: u64 = 10_000;
const PROBE_HEARTBEAT_US: u64 = 100_000;
const PROBE_LINE: usize =
    firmware_core::probe::max_line_len(CHIPS * firmware_core::leds::CHANNELS_PER_CHIP);

impl Probe {
    fn new(uart: Uart) -> Self {
        Self {
            uart,
            table_steps: 0,
            trigger: false,
            blanked: true,
            levels: [0; CHIPS * firmware_core::leds::CHANNELS_PER_CHIP],
            sent_at_us: None,
        }
    }

    /// Reports the outputs if they are due. Called after each `service` and before the host's
    /// bytes go out, so the line describing a change reaches the host no later than the reply
    /// acknowledging it.
    fn report(
        &mut self,
        now_us: u64,
        table_steps: i64,
        moving: bool,
        trigger: bool,
        blanked: bool,
        levels: &[u16],
    ) {
        let since_us = self.sent_at_us.map(|at| now_us.saturating_sub(at));
        let outputs_changed = trigger != self.trigger
            || blanked != self.blanked
            || levels != &self.levels[..levels.len().min(self.levels.len())];
        let moved = table_steps != self.table_steps;
        let due = match since_us {
            None => true,
            Some(since_us) => {
                outputs_changed
                    || (moved && (!moving || since_us >= PROBE_MOVING_US))
                    || since_us >= PROBE_HEARTBEAT_US
            }
        };
        if !due {
            return;
        }
        let leds = levels.len().min(self.levels.len());
        self.levels[..leds].copy_from_slice(&levels[..leds]);
        self.table_steps = table_steps;
        self.trigger = trigger;
        self.blanked = blanked;
        self.sent_at_us = Some(now_us);
        let mut line = [0u8; PROBE_LINE];
        let observation = firmware_core::probe::Observation {
            table_steps,
            trigger,
            blanked,
            levels: &self.levels[..leds],
        };
        let Some(len) = firmware_core::probe::encode(&observation, &mut line) else {
            return;
        };
        let mut at = 0;
        while at < len {
            at += self.uart.write_some(&line[at..len]);
        }
    }
}

fn clock_init() {
    // RCC: PLL (200 MHz) divided by SYSDIV + 1 = 4, USESYSDIV, no bypass.
    let rcc = read_reg(SYSCTL + 0x060);
    let rcc = (rcc & !(0xF << 23) & !(1 << 11)) | (3 << 23) | (1 << 22);
    write_reg(SYSCTL + 0x060, rcc);
    // Clock the watchdog, UART0, UART1, SSI0 and GPIO ports B, C and D.
    write_reg(SYSCTL + 0x100, read_reg(SYSCTL + 0x100) | (1 << 3));
    write_reg(SYSCTL + 0x104, read_reg(SYSCTL + 0x104) | 0b11 | (1 << 4));
    write_reg(SYSCTL + 0x108, read_reg(SYSCTL + 0x108) | 0b1110);
}

fn gpio_init() {
    let outputs = [
        PIN_STEP,
        PIN_DIR,
        PIN_ENABLE_N,
        PIN_XLAT,
        PIN_BLANK,
        PIN_TRIGGER,
    ]
    .iter()
    .fold(0u32, |mask, pin| mask | 1 << pin);
    write_reg(GPIO_B + 0x400, outputs); // DIR: outputs
    write_reg(GPIO_B + 0x51C, outputs); // DEN: digital enable
    write_reg(GPIO_D + 0x400, 1);
    write_reg(GPIO_D + 0x51C, 1);
    write_reg(GPIO_D + (1 << 2), 1);
    write_reg(GPIO_C + 0x400, 1 << 7);
    write_reg(GPIO_C + 0x51C, 1 << 7);
    write_reg(GPIO_C + ((1 << 7) << 2), 1 << 7);
    // BLANK high first (outputs dark), EN high (driver off) until the firmware decides.
    PortB(PIN_BLANK).set_high().ok();
    PortB(PIN_ENABLE_N).set_high().ok();
}

/// The board serial: the MAC address the flash user registers hold.
fn board_serial() -> [u8; 8] {
    let user0 = read_reg(SYSCTL + 0x1E0).to_le_bytes();
    let user1 = read_reg(SYSCTL + 0x1E4).to_le_bytes();
    [
        b'L', b'M', user0[0], user0[1], user0[2], user1[0], user1[1], user1[2],
    ]
}

const fn parse_u8(text: &str) -> u8 {
    let bytes = text.as_bytes();
    let mut value = 0u8;
    let mut i = 0;
    while i < bytes.len() {
        value = value * 10 + (bytes[i] - b'0');
        i += 1;
    }
    value
}

const fn parse_hex_u32(text: Option<&str>) -> u32 {
    let Some(text) = text else { return 0 };
    let bytes = text.as_bytes();
    let mut value = 0u32;
    let mut i = 0;
    while i < bytes.len() && i < 8 {
        let digit = match bytes[i] {
            b'0'..=b'9' => bytes[i] - b'0',
            b'a'..=b'f' => bytes[i] - b'a' + 10,
            b'A'..=b'F' => bytes[i] - b'A' + 10,
            _ => return 0,
        };
        value = value << 4 | digit as u32;
        i += 1;
    }
    value
}

const fn parse_u32_or(text: Option<&str>, default: u32) -> u32 {
    let Some(text) = text else { return default };
    let bytes = text.as_bytes();
    let mut value = 0u32;
    let mut i = 0;
    while i < bytes.len() {
        if !bytes[i].is_ascii_digit() {
            return default;
        }
        value = value * 10 + (bytes[i] - b'0') as u32;
        i += 1;
    }
    value
}

/// `RIG_BUILD_ID` (hex, the git commit) at build time.
const BUILD_ID: u32 = parse_hex_u32(option_env!("RIG_BUILD_ID"));
/// `RIG_SAFETY_TIMEOUT_MS` at build time: CI shortens the LED safety timeout to test it.
const SAFETY_TIMEOUT_MS: u32 = parse_u32_or(option_env!("RIG_SAFETY_TIMEOUT_MS"), 30_000);

#[entry]
fn main() -> ! {
    clock_init();
    gpio_init();
    let mut core =
        cortex_m::Peripherals::take().unwrap_or_else(|| cortex_m::peripheral::SCB::sys_reset());

    // SAFETY: read once at boot, before interrupts are enabled; any bit pattern is a valid
    // BootRecord (count_boot validates it).
    let boot_count = unsafe {
        (*core::ptr::addr_of_mut!(BOOT_RECORD))
            .assume_init_mut()
            .count_boot()
    };

    let config = ControllerConfig {
        led_count: (CHIPS * firmware_core::leds::CHANNELS_PER_CHIP) as u16,
        max_led_level: firmware_core::leds::MAX_LEVEL,
        steps_per_rev: STEPS_PER_REV,
        max_speed_steps_per_s: 4000,
        accel_steps_per_s2: 40_000,
        has_trigger: true,
        max_strobe_us: 2_000_000,
        safety_timeout_ms: SAFETY_TIMEOUT_MS,
        position_limit_steps: STEPS_PER_REV as i32 * 4,
        index_offset_steps: 0,
        identity: Identity {
            firmware_version: [
                parse_u8(env!("CARGO_PKG_VERSION_MAJOR")),
                parse_u8(env!("CARGO_PKG_VERSION_MINOR")),
                parse_u8(env!("CARGO_PKG_VERSION_PATCH")),
            ],
            build_id: BUILD_ID,
            board_serial: board_serial(),
            boot_count,
        },
    };
    critical_section::with(|cs| {
        TABLE.borrow(cs).replace(Some(EmulatedTurntable::new(
            STEPS_PER_REV,
            INDEX_AT_STEPS,
            INDEX_WIDTH_STEPS,
        )));
    });

    let leds = match Tlc5947Chain::<_, _, _, CHIPS>::new(
        Ssi0::init(),
        PortB(PIN_XLAT),
        PortB(PIN_BLANK),
    ) {
        Ok(leds) => leds,
        Err(_) => cortex_m::peripheral::SCB::sys_reset(),
    };
    let lines = Lines {
        trigger: PortB(PIN_TRIGGER),
        enable_n: PortB(PIN_ENABLE_N),
        stall: Inactive,
        driver_fault: Inactive,
    };
    let mut firmware = Firmware::new(config, &SHARED, leds, lines, Wdt0::start());
    let mut uart = Uart::init(UART0);
    let mut probe = Probe::new(Uart::init(UART1));

    core.SYST.set_clock_source(SystClkSource::Core);
    core.SYST.set_reload(SYSCLK_HZ / TICK_HZ - 1);
    core.SYST.clear_current();
    core.SYST.enable_interrupt();
    core.SYST.enable_counter();

    let mut received = [0u8; 64];
    let mut pending = [0u8; 256];
    let (mut pending_at, mut pending_len) = (0usize, 0usize);
    loop {
        let n = uart.read_available(&mut received);
        let now_us = critical_section::with(|cs| TICKS.borrow(cs).get()) * US_PER_TICK;
        firmware.service(now_us, &received[..n]);
        let (table_steps, moving) = critical_section::with(|cs| {
            let table = TABLE.borrow_ref(cs);
            let steps = table.as_ref().map_or(0, |t| t.mechanical_steps());
            (
                steps - INDEX_AT_STEPS as i64,
                SHARED.borrow_ref(cs).is_moving(),
            )
        });
        probe.report(
            now_us,
            table_steps,
            moving,
            firmware.trigger_high(),
            firmware.leds().is_blanked(),
            firmware.latched_levels(),
        );
        if pending_at == pending_len {
            pending_at = 0;
            pending_len = firmware.pop_output(&mut pending);
        }
        pending_at += uart.write_some(&pending[pending_at..pending_len]);
        // Sleep until the next step tick (50 µs): the loop still runs 20 000 times a second,
        // and QEMU idles instead of spinning a host core.
        cortex_m::asm::wfi();
    }
}

#[exception]
fn SysTick() {
    critical_section::with(|cs| {
        let ticks = TICKS.borrow(cs);
        ticks.set(ticks.get() + 1);
        let mut table = TABLE.borrow_ref_mut(cs);
        let Some(table) = table.as_mut() else { return };
        let levels = SHARED.borrow_ref_mut(cs).tick(table.index_active());
        table.apply(levels);
        drive_step_pins(levels);
    });
}

fn drive_step_pins(levels: StepLevels) {
    let mut dir = PortB(PIN_DIR);
    let mut step = PortB(PIN_STEP);
    if levels.forward {
        dir.set_high().ok();
    } else {
        dir.set_low().ok();
    }
    if levels.step {
        step.set_high().ok();
    } else {
        step.set_low().ok();
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // Dark and safe at once: BLANK high, driver off; then restart.
    PortB(PIN_BLANK).set_high().ok();
    PortB(PIN_ENABLE_N).set_high().ok();
    cortex_m::peripheral::SCB::sys_reset()
}
