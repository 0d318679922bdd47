//! ArUco markers, the identified squares of a ChArUco board: the three dictionaries such
//! boards use most (4×4_50, 5×5_100, 6×6_250) and reading a marker's bits from an image once
//! its four corners are known.
//!
//! The dictionaries are a standard's data, not something to re-derive: they are OpenCV's, as
//! `cv2.aruco.generateImageMarker` draws them, exported once by
//! `benches/calibration-vs-opencv/export_aruco_dictionaries.py` into
//! `calibration/data/aruco_dictionaries.txt` (the command is in that file's header), so a
//! board printed from OpenCV or any tool using its dictionaries reads here with the same ids.
//!
//! Finding markers in an image is [`crate::aruco_detect`]; interpolating a ChArUco board's
//! corners from them is [`crate::charuco`]. This module is what both build on.

use std::fmt;
use std::str::FromStr;

use nalgebra::Point2;
use thiserror::Error;

use crate::GrayImage;
use crate::geometry::{apply, view_homography};

/// The exported dictionaries (see the module documentation).
const DICTIONARY_DATA: &str = include_str!("../data/aruco_dictionaries.txt");

/// Cells of black border around a marker's bits (OpenCV's default, and every printed board's).
pub const BORDER_CELLS: u32 = 1;

/// Each cell is read as the mean of this many samples per axis, spread over its middle half:
/// clear of the blurred edges between cells even under perspective.
const CELL_SAMPLES: usize = 3;

/// Least contrast between the darkest and brightest cell, as a fraction of the brightest: a
/// marker is printed black on white; less is shading or an empty quadrilateral.
const MIN_CELL_CONTRAST: f64 = 0.3;

/// The predefined dictionaries available.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DictionaryName {
    /// 50 markers of 4×4 bits.
    Aruco4x4_50,
    /// 100 markers of 5×5 bits.
    Aruco5x5_100,
    /// 250 markers of 6×6 bits.
    Aruco6x6_250,
}

impl DictionaryName {
    /// The name as OpenCV spells it after `DICT_`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Aruco4x4_50 => "4X4_50",
            Self::Aruco5x5_100 => "5X5_100",
            Self::Aruco6x6_250 => "6X6_250",
        }
    }
}

impl fmt::Display for DictionaryName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DictionaryName {
    type Err = ArucoError;

    /// Parses `4x4_50`, `DICT_4X4_50`, `5x5_100`, `6x6_250` (any case).
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let upper = text.trim().to_ascii_uppercase();
        let bare = upper.strip_prefix("DICT_").unwrap_or(&upper);
        [Self::Aruco4x4_50, Self::Aruco5x5_100, Self::Aruco6x6_250]
            .into_iter()
            .find(|name| name.as_str() == bare)
            .ok_or_else(|| ArucoError::UnknownDictionary(text.to_string()))
    }
}

/// What went wrong with a dictionary.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ArucoError {
    /// Not one of the predefined dictionaries.
    #[error("unknown ArUco dictionary {0:?}: expected 4x4_50, 5x5_100 or 6x6_250")]
    UnknownDictionary(String),
    /// The exported data does not parse (a build with a damaged data file).
    #[error("calibration/data/aruco_dictionaries.txt line {line}: {reason}")]
    BadData {
        /// 1-based line.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// A dictionary of markers.
#[derive(Debug, Clone, PartialEq)]
pub struct Dictionary {
    /// Which one.
    pub name: DictionaryName,
    /// Bits along a side (without the border).
    pub marker_size: u32,
    /// Bit errors a read may have and still be identified: OpenCV's figure, half the
    /// dictionary's least distance between markers under rotation, rounded down.
    pub max_correction_bits: u32,
    /// Marker bits by id: row by row from the top-left, white = 1, most significant first.
    pub markers: Vec<u64>,
}

/// A marker read and identified.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Identified {
    /// Marker id in its dictionary.
    pub id: usize,
    /// Quarter turns clockwise that bring the bits as read to the marker's own orientation
    /// (0–3): the read's first corner is the marker's corner number `rotation`.
    pub rotation: u32,
    /// Bits that differed from the marker.
    pub bit_errors: u32,
}

impl Dictionary {
    /// One of the predefined dictionaries.
    pub fn predefined(name: DictionaryName) -> Result<Self, ArucoError> {
        let mut current: Option<(Dictionary, usize)> = None;
        for (index, line) in DICTIONARY_DATA.lines().enumerate() {
            let bad = |reason: &str| ArucoError::BadData {
                line: index + 1,
                reason: reason.to_string(),
            };
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if let Some(header) = line.strip_prefix("dictionary ") {
                if let Some((dictionary, count)) = current.take()
                    && dictionary.name == name
                {
                    return finish(dictionary, count, index);
                }
                let fields: Vec<&str> = header.split_whitespace().collect();
                let [found, size, correction, count] = fields[..] else {
                    return Err(bad("expected NAME MARKER_SIZE MAX_CORRECTION_BITS COUNT"));
                };
                let number = |text: &str| text.parse::<u32>().map_err(|_| bad("not a number"));
                let marker_size = number(size)?;
                if !(1..=8).contains(&marker_size) {
                    return Err(bad("marker size must be 1–8 bits"));
                }
                current = DictionaryName::from_str(found).ok().map(|found| {
                    (
                        Dictionary {
                            name: found,
                            marker_size,
                            max_correction_bits: 0,
                            markers: Vec::new(),
                        },
                        0,
                    )
                });
                if let Some((dictionary, expected)) = current.as_mut() {
                    dictionary.max_correction_bits = number(correction)?;
                    *expected = number(count)? as usize;
                }
                continue;
            }
            if let Some((dictionary, _)) = current.as_mut() {
                let bits = u64::from_str_radix(line, 16).map_err(|_| bad("not hexadecimal"))?;
                dictionary.markers.push(bits);
            }
        }
        match current {
            Some((dictionary, count)) if dictionary.name == name => {
                finish(dictionary, count, DICTIONARY_DATA.lines().count())
            }
            _ => Err(ArucoError::UnknownDictionary(name.to_string())),
        }
    }

    /// Bits in a marker.
    pub fn bit_count(&self) -> u32 {
        self.marker_size * self.marker_size
    }

    /// The bits turned a quarter turn clockwise.
    pub fn rotate(&self, bits: u64) -> u64 {
        let n = self.marker_size;
        let mut turned = 0u64;
        for row in 0..n {
            for column in 0..n {
                // Turned clockwise, cell (row, column) shows what was at (n−1−column, row).
                let source = (n - 1 - column) * n + row;
                let bit = (bits >> (self.bit_count() - 1 - source)) & 1;
                turned |= bit << (self.bit_count() - 1 - (row * n + column));
            }
        }
        turned
    }

    /// The marker these bits are, in any of the four orientations, with at most
    /// [`Dictionary::max_correction_bits`] wrong; the nearest if several (ties to the lowest
    /// id, so the answer depends only on the bits).
    pub fn identify(&self, bits: u64) -> Option<Identified> {
        let mut best: Option<Identified> = None;
        let mut turned = bits;
        for rotation in 0..4 {
            for (id, &marker) in self.markers.iter().enumerate() {
                let bit_errors = (turned ^ marker).count_ones();
                if bit_errors <= self.max_correction_bits
                    && best.is_none_or(|b| bit_errors < b.bit_errors)
                {
                    best = Some(Identified {
                        id,
                        rotation,
                        bit_errors,
                    });
                }
            }
            turned = self.rotate(turned);
        }
        best
    }
}

fn finish(dictionary: Dictionary, count: usize, line: usize) -> Result<Dictionary, ArucoError> {
    if dictionary.markers.len() != count {
        return Err(ArucoError::BadData {
            line,
            reason: format!(
                "{} has {} markers, its header says {count}",
                dictionary.name,
                dictionary.markers.len()
            ),
        });
    }
    Ok(dictionary)
}

/// Reads the bits of a marker whose outer corners (the border's, in the marker's clockwise
/// order from its top-left as printed) lie at `corners` in the image: each cell's mean over
/// its middle half, thresholded midway between the darkest and brightest cell. `None` when the
/// cells have too little contrast or the border is not black all round (not a marker).
pub fn read_marker(
    image: &GrayImage,
    corners: &[Point2<f64>; 4],
    dictionary: &Dictionary,
) -> Option<u64> {
    let cells = dictionary.marker_size + 2 * BORDER_CELLS;
    let span = cells as f64;
    let square = [
        Point2::new(0.0, 0.0),
        Point2::new(span, 0.0),
        Point2::new(span, span),
        Point2::new(0.0, span),
    ];
    let map = view_homography(&square, corners)?;
    let mut values = Vec::with_capacity((cells * cells) as usize);
    for row in 0..cells {
        for column in 0..cells {
            let mut sum = 0.0;
            for sy in 0..CELL_SAMPLES {
                for sx in 0..CELL_SAMPLES {
                    let offset = |k: usize| 0.25 + 0.5 * (k as f64 + 0.5) / CELL_SAMPLES as f64;
                    let p = apply(
                        &map,
                        Point2::new(column as f64 + offset(sx), row as f64 + offset(sy)),
                    )?;
                    sum += image.sample(p.x, p.y) as f64;
                }
            }
            values.push(sum / (CELL_SAMPLES * CELL_SAMPLES) as f64);
        }
    }
    let (low, high) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if !(high > 0.0 && (high - low) >= MIN_CELL_CONTRAST * high) {
        return None;
    }
    let threshold = (low + high) / 2.0;
    let is_border = |row: u32, column: u32| {
        row < BORDER_CELLS
            || column < BORDER_CELLS
            || row >= cells - BORDER_CELLS
            || column >= cells - BORDER_CELLS
    };
    let mut bits = 0u64;
    for row in 0..cells {
        for column in 0..cells {
            let white = values[(row * cells + column) as usize] > threshold;
            if is_border(row, column) {
                if white {
                    return None;
                }
            } else {
                bits = (bits << 1) | u64::from(white);
            }
        }
    }
    Some(bits)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn all() -> Vec<Dictionary> {
        [
            DictionaryName::Aruco4x4_50,
            DictionaryName::Aruco5x5_100,
            DictionaryName::Aruco6x6_250,
        ]
        .into_iter()
        .map(|name| Dictionary::predefined(name).unwrap())
        .collect()
    }

    #[test]
    fn the_dictionaries_have_opencvs_sizes_and_names_parse_both_ways() {
        let sizes: Vec<(u32, usize, u32)> = all()
            .iter()
            .map(|d| (d.marker_size, d.markers.len(), d.max_correction_bits))
            .collect();
        assert_eq!(sizes, vec![(4, 50, 1), (5, 100, 3), (6, 250, 5)]);
        assert_eq!(
            "dict_6x6_250".parse::<DictionaryName>().unwrap(),
            DictionaryName::Aruco6x6_250
        );
        assert_eq!(
            "5X5_100".parse::<DictionaryName>().unwrap(),
            DictionaryName::Aruco5x5_100
        );
        let error = "7x7_1000".parse::<DictionaryName>().unwrap_err();
        assert!(error.to_string().contains("4x4_50"), "{error}");
    }

    /// The property that makes `max_correction_bits` safe: any two markers, in any relative
    /// rotation (and a marker against its own turns), differ in more than twice that many
    /// bits, so a read with that many errors is still nearest its own marker.
    #[test]
    fn markers_are_far_enough_apart_for_the_correction_they_allow() {
        for dictionary in all() {
            let mut least = u32::MAX;
            for (a, &first) in dictionary.markers.iter().enumerate() {
                let mut turned = first;
                for rotation in 0..4 {
                    for (b, &second) in dictionary.markers.iter().enumerate() {
                        if a == b && rotation == 0 {
                            continue;
                        }
                        least = least.min((turned ^ second).count_ones());
                    }
                    turned = dictionary.rotate(turned);
                }
            }
            assert!(
                least > 2 * dictionary.max_correction_bits,
                "{}: least distance {least}, correction {}",
                dictionary.name,
                dictionary.max_correction_bits
            );
        }
    }

    #[test]
    fn four_quarter_turns_are_the_identity_and_one_moves_the_top_left_to_the_top_right() {
        let dictionary = Dictionary::predefined(DictionaryName::Aruco4x4_50).unwrap();
        let top_left = 1u64 << 15;
        assert_eq!(dictionary.rotate(top_left), 1u64 << 12);
        for &marker in &dictionary.markers {
            let mut turned = marker;
            for _ in 0..4 {
                turned = dictionary.rotate(turned);
            }
            assert_eq!(turned, marker);
        }
    }

    /// Renders a marker (border included) into `image` by the homography from marker cells
    /// to pixels, 4×4 sub-samples per pixel.
    fn draw_marker(image: &mut GrayImage, dictionary: &Dictionary, id: usize, map: &Matrix3<f64>) {
        let cells = dictionary.marker_size + 2;
        let inverse = map.try_inverse().unwrap();
        let bits = dictionary.markers[id];
        for y in 0..image.height {
            for x in 0..image.width {
                let mut sum = 0.0;
                let mut inside = 0;
                for s in 0..16 {
                    let p = Point2::new(
                        x as f64 + (s % 4) as f64 / 4.0 - 0.375,
                        y as f64 + (s / 4) as f64 / 4.0 - 0.375,
                    );
                    let q = apply(&inverse, p).unwrap();
                    if q.x < 0.0 || q.y < 0.0 || q.x >= cells as f64 || q.y >= cells as f64 {
                        continue;
                    }
                    inside += 1;
                    let (column, row) = (q.x as u32, q.y as u32);
                    let border = row == 0 || column == 0 || row == cells - 1 || column == cells - 1;
                    let white = !border && {
                        let index = (row - 1) * dictionary.marker_size + column - 1;
                        (bits >> (dictionary.bit_count() - 1 - index)) & 1 == 1
                    };
                    sum += if white { 0.9 } else { 0.05 };
                }
                if inside > 0 {
                    let pixel = &mut image.pixels[(y * image.width + x) as usize];
                    let outside = f64::from(*pixel) * (16 - inside) as f64;
                    *pixel = ((sum + outside) / 16.0) as f32;
                }
            }
        }
    }

    #[test]
    fn markers_seen_in_perspective_with_noise_read_as_their_ids_and_turns() {
        let mut rng = StdRng::seed_from_u64(4);
        for dictionary in all() {
            for trial in 0..12 {
                let id = rng.random_range(0..dictionary.markers.len());
                let cells = (dictionary.marker_size + 2) as f64;
                // A quadrilateral of ~90 px, in perspective, starting at a random corner.
                let quad = [
                    Point2::new(40.0 + rng.random_range(-8.0..8.0), 35.0),
                    Point2::new(140.0, 30.0 + rng.random_range(-8.0..8.0)),
                    Point2::new(150.0 + rng.random_range(-10.0..10.0), 125.0),
                    Point2::new(30.0, 120.0 + rng.random_range(-8.0..8.0)),
                ];
                let square = [
                    Point2::new(0.0, 0.0),
                    Point2::new(cells, 0.0),
                    Point2::new(cells, cells),
                    Point2::new(0.0, cells),
                ];
                let map = view_homography(&square, &quad).unwrap();
                let mut image = GrayImage::new(180, 160, vec![0.8; 180 * 160]);
                draw_marker(&mut image, &dictionary, id, &map);
                for value in &mut image.pixels {
                    *value += 0.03 * (rng.random::<f32>() - 0.5) * 3.4;
                }
                // Read it starting from another of its corners: the turn must come back.
                let start = trial % 4;
                let corners: [Point2<f64>; 4] = std::array::from_fn(|k| quad[(k + start) % 4]);
                let bits = read_marker(&image, &corners, &dictionary)
                    .unwrap_or_else(|| panic!("{} id {id}: no marker read", dictionary.name));
                let found = dictionary
                    .identify(bits)
                    .unwrap_or_else(|| panic!("{} id {id}: bits {bits:x}", dictionary.name));
                assert_eq!(found.id, id, "{}", dictionary.name);
                assert_eq!(found.bit_errors, 0, "{} id {id}", dictionary.name);
                assert_eq!(found.rotation, start as u32, "{}", dictionary.name);
            }
        }
    }

    #[test]
    fn up_to_the_correction_bits_flipped_still_identify_and_blank_quads_are_not_markers() {
        for dictionary in all() {
            let mut rng = StdRng::seed_from_u64(dictionary.marker_size as u64);
            for id in [
                0,
                dictionary.markers.len() / 2,
                dictionary.markers.len() - 1,
            ] {
                let mut bits = dictionary.markers[id];
                let mut flipped = std::collections::HashSet::new();
                while flipped.len() < dictionary.max_correction_bits as usize {
                    flipped.insert(rng.random_range(0..dictionary.bit_count()));
                }
                for bit in flipped {
                    bits ^= 1 << bit;
                }
                let found = dictionary.identify(bits).unwrap();
                assert_eq!((found.id, found.rotation), (id, 0), "{}", dictionary.name);
            }
            let blank = GrayImage::new(100, 100, vec![0.7; 100 * 100]);
            let quad = [
                Point2::new(10.0, 10.0),
                Point2::new(90.0, 10.0),
                Point2::new(90.0, 90.0),
                Point2::new(10.0, 90.0),
            ];
            assert_eq!(read_marker(&blank, &quad, &dictionary), None);
        }
    }
}
