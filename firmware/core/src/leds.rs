//! A daisy chain of TLC5947 constant-current LED drivers: 24 channels of 12-bit PWM per chip,
//! loaded over SPI (SCLK, SIN) and latched by XLAT; BLANK high switches every output off.
//!
//! The chain is one long shift register: the first bit shifted in ends at the far end, so
//! the frame starts with the last chip's channel 23 and ends with the first chip's channel 0,
//! each channel 12 bits MSB first (two channels in three bytes). LED `n` is chip `n / 24`
//! (counted from the microcontroller), channel `n % 24`.
//!
//! BLANK is wired with a pull-up (see docs/hardware.md) so the outputs are dark while the
//! microcontroller is in reset, and [`Tlc5947Chain::new`] loads zeros before it releases BLANK:
//! a watchdog reset never leaves an LED lit.

use embedded_hal::digital::OutputPin;
use embedded_hal::spi::SpiBus;

/// Channels per TLC5947.
pub const CHANNELS_PER_CHIP: usize = 24;
/// Bytes per chip in the shift frame (24 × 12 bits).
pub const BYTES_PER_CHIP: usize = CHANNELS_PER_CHIP * 12 / 8;
/// Highest level (12 bits).
pub const MAX_LEVEL: u16 = 4095;

/// Something the chain failed at (the SPI bus or a control pin).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LedChainError<S, P> {
    /// The SPI transfer failed.
    Spi(S),
    /// XLAT or BLANK could not be driven.
    Pin(P),
}

/// `CHIPS` TLC5947s in a chain (4 drive 96 LEDs).
pub struct Tlc5947Chain<SPI, XLAT, BLANK, const CHIPS: usize> {
    spi: SPI,
    xlat: XLAT,
    blank: BLANK,
    blanked: bool,
}

impl<SPI, XLAT, BLANK, const CHIPS: usize> Tlc5947Chain<SPI, XLAT, BLANK, CHIPS>
where
    SPI: SpiBus,
    XLAT: OutputPin,
    BLANK: OutputPin<Error = XLAT::Error>,
{
    /// LED channels of the chain.
    pub const CHANNELS: usize = CHIPS * CHANNELS_PER_CHIP;

    /// Takes the bus and pins, blanks the outputs, loads all zeros, and un-blanks.
    pub fn new(
        spi: SPI,
        xlat: XLAT,
        blank: BLANK,
    ) -> Result<Self, LedChainError<SPI::Error, XLAT::Error>> {
        let mut chain = Self {
            spi,
            xlat,
            blank,
            blanked: false,
        };
        chain.set_blank(true)?;
        chain.write(&[])?;
        chain.set_blank(false)?;
        Ok(chain)
    }

    /// Shifts `levels` (LED 0 first; missing LEDs are off, levels clamped to 12 bits) into
    /// the chain and latches them.
    pub fn write(&mut self, levels: &[u16]) -> Result<(), LedChainError<SPI::Error, XLAT::Error>> {
        let level = |channel: usize| levels.get(channel).copied().unwrap_or(0).min(MAX_LEVEL);
        // Channels in shift order: highest first, in pairs (high, low) → three bytes.
        let mut channel = Self::CHANNELS;
        while channel >= 2 {
            let (high, low) = (level(channel - 1), level(channel - 2));
            let bytes = [
                (high >> 4) as u8,
                (((high & 0xF) << 4) | (low >> 8)) as u8,
                (low & 0xFF) as u8,
            ];
            self.spi.write(&bytes).map_err(LedChainError::Spi)?;
            channel -= 2;
        }
        self.spi.flush().map_err(LedChainError::Spi)?;
        self.xlat.set_high().map_err(LedChainError::Pin)?;
        self.xlat.set_low().map_err(LedChainError::Pin)?;
        Ok(())
    }

    /// Switches every output off (true) or back to the latched levels (false), at once.
    pub fn set_blank(&mut self, blank: bool) -> Result<(), LedChainError<SPI::Error, XLAT::Error>> {
        if blank {
            self.blank.set_high().map_err(LedChainError::Pin)?;
        } else {
            self.blank.set_low().map_err(LedChainError::Pin)?;
        }
        self.blanked = blank;
        Ok(())
    }

    /// Whether BLANK holds the outputs off.
    pub fn is_blanked(&self) -> bool {
        self.blanked
    }

    /// Gives back the bus and pins.
    pub fn release(self) -> (SPI, XLAT, BLANK) {
        (self.spi, self.xlat, self.blank)
    }
}
