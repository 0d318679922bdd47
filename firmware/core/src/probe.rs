//! The emulated board's view of its own outputs, for the camera that stands in for a real one.
//!
//! On a real rig the camera sees photons: the object at the angle the motor really turned it
//! to, lit by whatever the LED chain really latched. Under QEMU there are no photons, so the
//! emulated board (`firmware/lm3s6965`) reports what a camera would see on a second UART: the
//! emulated table's true position (counted from its STEP pulses, relative to the index flag,
//! not the firmware's belief), the levels latched into the LED chain, whether the chain is
//! blanked, and the trigger line. The host's virtual camera renders from those lines alone
//! (`sim::emulated_board`), so a capture through the emulated firmware images exactly what
//! that firmware drove.
//!
//! One line per change, in ASCII so a person can read it off the pty:
//!
//! ```text
//! S <table steps from the index> <trigger 0|1> <blanked 0|1> <LED count> <level as 3 hex digits>…\n
//! ```
//!
//! e.g. `S -700 0 1 2 000FFF\n`: the table 700 steps before the index, trigger low, chain
//! blanked, LED 0 at 0 and LED 1 at 4095. Levels are 12-bit (TLC5947).
//!
//! This is a test instrument of the emulated board only: the RP2040 board has real LEDs and no
//! probe.

/// One observation of the board's outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Observation<'a> {
    /// The table's true position, in steps from the index flag's leading edge.
    pub table_steps: i64,
    /// Whether the camera trigger line is high.
    pub trigger: bool,
    /// Whether the LED chain is blanked (all outputs dark whatever is latched).
    pub blanked: bool,
    /// The levels latched into the chain, one per LED.
    pub levels: &'a [u16],
}

/// Longest line [`encode`] writes: the header (at most 32 bytes) and 3 hex digits per LED.
pub const fn max_line_len(leds: usize) -> usize {
    32 + 3 * leds + 1
}

/// Writes `observation` as one line into `out`; returns its length, or `None` when `out` is
/// shorter than [`max_line_len`] for its LED count.
pub fn encode(observation: &Observation<'_>, out: &mut [u8]) -> Option<usize> {
    if out.len() < max_line_len(observation.levels.len()) {
        return None;
    }
    let mut at = 0;
    let mut put = |byte: u8| {
        out[at] = byte;
        at += 1;
    };
    put(b'S');
    put(b' ');
    put_decimal(observation.table_steps, &mut put);
    put(b' ');
    put(if observation.trigger { b'1' } else { b'0' });
    put(b' ');
    put(if observation.blanked { b'1' } else { b'0' });
    put(b' ');
    put_decimal(observation.levels.len() as i64, &mut put);
    put(b' ');
    for &level in observation.levels {
        let level = level.min(0xFFF);
        for shift in [8, 4, 0] {
            put(HEX[((level >> shift) & 0xF) as usize]);
        }
    }
    put(b'\n');
    Some(at)
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

fn put_decimal(value: i64, put: &mut impl FnMut(u8)) {
    if value < 0 {
        put(b'-');
    }
    let mut magnitude = value.unsigned_abs();
    let mut digits = [0u8; 20];
    let mut n = 0;
    loop {
        digits[n] = b'0' + (magnitude % 10) as u8;
        n += 1;
        magnitude /= 10;
        if magnitude == 0 {
            break;
        }
    }
    for &digit in digits[..n].iter().rev() {
        put(digit);
    }
}

/// What [`decode`] read besides the levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decoded {
    /// See [`Observation::table_steps`].
    pub table_steps: i64,
    /// See [`Observation::trigger`].
    pub trigger: bool,
    /// See [`Observation::blanked`].
    pub blanked: bool,
    /// LEDs in the line (their levels are the first this many of the slice given).
    pub leds: usize,
}

/// Reads one line (with or without its newline) written by [`encode`], the levels into
/// `levels`; `None` for anything else (a torn line, garbage, more LEDs than `levels` holds).
pub fn decode(line: &[u8], levels: &mut [u16]) -> Option<Decoded> {
    let line = line.strip_suffix(b"\n").unwrap_or(line);
    let mut fields = line.split(|&b| b == b' ');
    if fields.next()? != b"S" {
        return None;
    }
    let table_steps = parse_decimal(fields.next()?)?;
    let trigger = parse_flag(fields.next()?)?;
    let blanked = parse_flag(fields.next()?)?;
    let leds = usize::try_from(parse_decimal(fields.next()?)?).ok()?;
    let hex = fields.next().unwrap_or(b"");
    if fields.next().is_some() || leds > levels.len() || hex.len() != 3 * leds {
        return None;
    }
    for (level, digits) in levels.iter_mut().zip(hex.chunks_exact(3)) {
        let mut value = 0u16;
        for &digit in digits {
            let nibble = match digit {
                b'0'..=b'9' => digit - b'0',
                b'A'..=b'F' => digit - b'A' + 10,
                _ => return None,
            };
            value = value << 4 | nibble as u16;
        }
        *level = value;
    }
    Some(Decoded {
        table_steps,
        trigger,
        blanked,
        leds,
    })
}

fn parse_flag(field: &[u8]) -> Option<bool> {
    match field {
        b"0" => Some(false),
        b"1" => Some(true),
        _ => None,
    }
}

fn parse_decimal(field: &[u8]) -> Option<i64> {
    let (negative, digits) = match field.split_first()? {
        (b'-', rest) => (true, rest),
        _ => (false, field),
    };
    if digits.is_empty() || digits.len() > 18 {
        return None;
    }
    let mut value = 0i64;
    for &digit in digits {
        if !digit.is_ascii_digit() {
            return None;
        }
        value = value * 10 + (digit - b'0') as i64;
    }
    Some(if negative { -value } else { value })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_example_decodes() {
        let mut levels = [0u16; 4];
        let decoded = decode(b"S -700 0 1 2 000FFF\n", &mut levels).unwrap();
        assert_eq!(
            decoded,
            Decoded {
                table_steps: -700,
                trigger: false,
                blanked: true,
                leds: 2
            }
        );
        assert_eq!(&levels[..2], &[0, 4095]);
    }

    #[test]
    fn lines_round_trip() {
        let levels: [u16; 96] = core::array::from_fn(|i| (i as u16 * 43) & 0xFFF);
        for table_steps in [0, -1, 3199, -123_456_789, i64::MAX / 1000] {
            let observation = Observation {
                table_steps,
                trigger: table_steps % 2 == 0,
                blanked: table_steps < 0,
                levels: &levels,
            };
            let mut line = [0u8; max_line_len(96)];
            let n = encode(&observation, &mut line).unwrap();
            let mut back = [0u16; 96];
            let decoded = decode(&line[..n], &mut back).unwrap();
            assert_eq!(decoded.table_steps, table_steps);
            assert_eq!(decoded.trigger, observation.trigger);
            assert_eq!(decoded.blanked, observation.blanked);
            assert_eq!(decoded.leds, 96);
            assert_eq!(back, levels);
        }
    }

    #[test]
    fn torn_and_foreign_lines_are_refused() {
        let mut levels = [0u16; 2];
        for bad in [
            &b"S -700 0 1 2 000FF"[..],
            b"S -700 0 1 3 000FFF",
            b"S 1 2 1 0 ",
            b"X 1 0 0 0 ",
            b"S 1 0 0 2 000FFG",
            b"",
            b"S 99999999999999999999 0 0 0 ",
            b"S 1 0 0 3 000000000",
        ] {
            assert_eq!(
                decode(bad, &mut levels),
                None,
                "{:?}",
                core::str::from_utf8(bad)
            );
        }
    }

    #[test]
    fn a_short_buffer_is_refused_not_overrun() {
        let levels = [1u16; 8];
        let observation = Observation {
            table_steps: 1,
            trigger: false,
            blanked: false,
            levels: &levels,
        };
        let mut out = [0u8; 20];
        assert_eq!(encode(&observation, &mut out), None);
    }
}
