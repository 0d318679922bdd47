//! The boot counter: a record in RAM that the startup code does not clear, so it survives
//! watchdog and reset-pin restarts (not a power cycle, which the host notices anyway: the
//! controller no longer knows its session).

/// Marks a record written by this firmware (a fresh power-up leaves random RAM).
const MAGIC: u32 = 0xB007_C0DE;

/// The record; place it in a section the startup code leaves alone (`.uninit` with
/// cortex-m-rt).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct BootRecord {
    magic: u32,
    count: u32,
    check: u32,
}

impl BootRecord {
    /// A record as a fresh power-up might leave it (tests use it).
    pub const fn garbage(word: u32) -> Self {
        Self {
            magic: word,
            count: word,
            check: word,
        }
    }

    /// The record as three words (for boards that keep it in registers that survive a reset,
    /// like the RP2040's watchdog scratch registers).
    pub const fn from_words(words: [u32; 3]) -> Self {
        Self {
            magic: words[0],
            count: words[1],
            check: words[2],
        }
    }

    /// The three words to store.
    pub const fn words(&self) -> [u32; 3] {
        [self.magic, self.count, self.check]
    }

    /// Counts this boot and returns its number: 1 when the record was not valid (first boot
    /// since power-up), else one more than the last.
    pub fn count_boot(&mut self) -> u32 {
        let valid = self.magic == MAGIC && self.check == !(self.count ^ MAGIC);
        let count = if valid {
            self.count.wrapping_add(1).max(1)
        } else {
            1
        };
        *self = Self {
            magic: MAGIC,
            count,
            check: !(count ^ MAGIC),
        };
        count
    }
}
