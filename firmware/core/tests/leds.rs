//! The TLC5947 chain against embedded-hal mocks: the exact bits on SIN, the XLAT pulse after
//! them, and BLANK.

use embedded_hal_mock::eh1::digital::{Mock as PinMock, State, Transaction as Pin};
use embedded_hal_mock::eh1::spi::{Mock as SpiMock, Transaction as Spi};
use firmware_core::Tlc5947Chain;

/// The shift frame of one chip as 3-byte groups, highest channel pair first.
fn frame(levels: &[u16; 24]) -> Vec<Spi<u8>> {
    let mut out = Vec::new();
    for pair in (0..12).rev() {
        let (high, low) = (levels[2 * pair + 1], levels[2 * pair]);
        out.push(Spi::write_vec(vec![
            (high >> 4) as u8,
            (((high & 0xF) << 4) | (low >> 8)) as u8,
            low as u8,
        ]));
    }
    out.push(Spi::flush());
    out
}

#[test]
fn start_up_blanks_loads_zeros_latches_then_unblanks_and_a_write_shifts_the_highest_channel_first()
{
    let mut levels = [0u16; 24];
    levels[0] = 0xABC;
    levels[1] = 0x123;
    levels[23] = 0xFFF;
    let mut spi_expect = frame(&[0; 24]);
    spi_expect.extend(frame(&levels));
    // Spot-check the packing by hand: the first group holds channels 23 and 22, the last
    // channels 1 and 0.
    assert_eq!(spi_expect[13], Spi::write_vec(vec![0xFF, 0xF0, 0x00]));
    assert_eq!(spi_expect[24], Spi::write_vec(vec![0x12, 0x3A, 0xBC]));
    let mut spi = SpiMock::new(&spi_expect);
    let mut xlat = PinMock::new(&[
        Pin::set(State::High),
        Pin::set(State::Low),
        Pin::set(State::High),
        Pin::set(State::Low),
    ]);
    let mut blank = PinMock::new(&[Pin::set(State::High), Pin::set(State::Low)]);
    let mut chain: Tlc5947Chain<_, _, _, 1> =
        Tlc5947Chain::new(spi.clone(), xlat.clone(), blank.clone()).unwrap();
    assert!(!chain.is_blanked());
    // Levels above 12 bits are clamped, LEDs beyond the slice are off.
    let mut given = levels.to_vec();
    given[23] = 0xFFFF;
    chain.write(&given).unwrap();
    drop(chain);
    spi.done();
    xlat.done();
    blank.done();
}

#[test]
fn four_chips_take_144_bytes_with_led_24_on_the_second_chip() {
    let mut expect = Vec::new();
    for _ in 0..4 {
        expect.extend(frame(&[0; 24]).into_iter().take(12));
    }
    expect.push(Spi::flush());
    let mut one_on_chip_1 = Vec::new();
    for chip in (0..4).rev() {
        let mut levels = [0u16; 24];
        if chip == 1 {
            levels[0] = 4095;
        }
        one_on_chip_1.extend(frame(&levels).into_iter().take(12));
    }
    one_on_chip_1.push(Spi::flush());
    let mut all = expect.clone();
    all.extend(one_on_chip_1);
    let mut spi = SpiMock::new(&all);
    let pulses = [Pin::set(State::High), Pin::set(State::Low)];
    let mut xlat = PinMock::new(&[pulses.clone(), pulses].concat());
    let mut blank = PinMock::new(&[Pin::set(State::High), Pin::set(State::Low)]);
    let mut chain: Tlc5947Chain<_, _, _, 4> =
        Tlc5947Chain::new(spi.clone(), xlat.clone(), blank.clone()).unwrap();
    let mut levels = [0u16; 96];
    levels[24] = 4095;
    chain.write(&levels).unwrap();
    drop(chain);
    spi.done();
    xlat.done();
    blank.done();
}
