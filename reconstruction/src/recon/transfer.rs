//! The one boundary where the reconstruction's data crosses between the host and the tensor
//! device: every upload and every readback of the optimisation and the priors goes through
//! [`upload`], [`upload_indices`], [`read_scalar`] and [`read_values`], which count the bytes
//! each way and the sync points (a readback waits for the device to finish the work queued
//! before it).
//!
//! Why count: on a GPU the per-iteration traffic, not the arithmetic, decides the iteration
//! time while the host builds the batches, and a sync per loss term stalls the queue. The
//! counts are per thread (the optimisation runs on one), so tests running side by side do not
//! mix their figures; [`counts`] reads them, and [`TransferCounts::since`] gives an interval's.
//! On flex (the CPU backend) the "device" is host memory: the counts then say what a GPU
//! would be sent.

use burn::backend::DispatchDevice;
use burn::backend::flex::FlexTensor;
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::cell::Cell;

/// Whether `device` is a graphics card (not a CPU backend or a software rasterizer such as
/// lavapipe): where batch sizes and kernel choices tuned for a GPU apply.
pub fn is_graphics_card(device: &Device) -> bool {
    device
        .identity()
        .is_some_and(|identity| identity.physical.is_some())
}

/// Whether `device` keeps its tensors in host memory (flex, the CPU backend): there a tensor
/// built from host values is the device's own copy, and nothing crosses a bus.
pub fn is_host_memory(device: &Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// A flex float tensor's values, row-major: borrowed where flex holds them contiguously as
/// `f32`, else converted. For the host-loop kernels on flex, which read the device's own
/// memory; nothing crosses a bus, so nothing is counted.
pub(crate) fn flex_floats(tensor: &FlexTensor) -> Cow<'_, [f32]> {
    match tensor.as_slice::<f32>() {
        Some(values) => Cow::Borrowed(values),
        None => Cow::Owned(
            tensor
                .clone()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("a float tensor converts to f32"),
        ),
    }
}

/// Points per evaluation batch of the inference field on `device` (mesh grids, surface
/// errors): one readback each. A card takes 2²⁰ at once; a CPU keeps 2¹⁶, where a larger batch
/// only costs memory.
pub fn evaluation_batch(device: &Device) -> usize {
    if is_graphics_card(device) {
        1 << 20
    } else {
        1 << 16
    }
}

/// Bytes and sync points counted on this thread since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransferCounts {
    /// Bytes uploaded (host → device).
    pub host_to_device_bytes: u64,
    /// Bytes read back (device → host).
    pub device_to_host_bytes: u64,
    /// Uploads (each a separate transfer).
    pub uploads: u64,
    /// Readbacks, each a sync point: the host waits for the device's queue.
    pub syncs: u64,
}

impl TransferCounts {
    /// What was counted between `earlier` and `self`.
    pub fn since(&self, earlier: &TransferCounts) -> TransferCounts {
        TransferCounts {
            host_to_device_bytes: self.host_to_device_bytes - earlier.host_to_device_bytes,
            device_to_host_bytes: self.device_to_host_bytes - earlier.device_to_host_bytes,
            uploads: self.uploads - earlier.uploads,
            syncs: self.syncs - earlier.syncs,
        }
    }

    /// The sum of two intervals.
    pub fn plus(&self, other: &TransferCounts) -> TransferCounts {
        TransferCounts {
            host_to_device_bytes: self.host_to_device_bytes + other.host_to_device_bytes,
            device_to_host_bytes: self.device_to_host_bytes + other.device_to_host_bytes,
            uploads: self.uploads + other.uploads,
            syncs: self.syncs + other.syncs,
        }
    }
}

thread_local! {
    static COUNTS: Cell<TransferCounts> = const { Cell::new(TransferCounts {
        host_to_device_bytes: 0,
        device_to_host_bytes: 0,
        uploads: 0,
        syncs: 0,
    }) };
}

/// This thread's counts so far.
pub fn counts() -> TransferCounts {
    COUNTS.with(Cell::get)
}

fn count(update: impl FnOnce(&mut TransferCounts)) {
    COUNTS.with(|cell| {
        let mut counts = cell.get();
        update(&mut counts);
        cell.set(counts);
    });
}

/// Uploads `values` (row-major, `shape`) to `device`.
pub fn upload<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    let bytes = (values.len() * std::mem::size_of::<f32>()) as u64;
    count(|c| {
        c.host_to_device_bytes += bytes;
        c.uploads += 1;
    });
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Uploads integer indices to `device` (sent as 32-bit, what the backends' index type holds).
pub fn upload_indices(values: Vec<i32>, device: &Device) -> Tensor<1, Int> {
    let n = values.len();
    upload_ints(values, [n], device)
}

/// Uploads an integer tensor (row-major, `shape`; sent as 32-bit) to `device`.
pub fn upload_ints<const D: usize>(
    values: Vec<i32>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Int> {
    let bytes = (values.len() * std::mem::size_of::<i32>()) as u64;
    count(|c| {
        c.host_to_device_bytes += bytes;
        c.uploads += 1;
    });
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Reads an integer tensor's values back, row-major (one sync point).
pub fn read_ints<const D: usize>(tensor: Tensor<D, Int>) -> anyhow::Result<Vec<i64>> {
    let data = tensor.into_data();
    let values: Vec<i64> = match data.clone().try_to_vec::<i64>() {
        Ok(values) => values,
        Err(_) => data
            .convert::<i64>()
            .try_to_vec::<i64>()
            .map_err(|e| anyhow::anyhow!("reading integers back from the device: {e:?}"))?,
    };
    count(|c| {
        c.device_to_host_bytes += (values.len() * std::mem::size_of::<i32>()) as u64;
        c.syncs += 1;
    });
    Ok(values)
}

/// Reads a one-element tensor back (one sync point).
pub fn read_scalar(tensor: Tensor<1>) -> f32 {
    count(|c| {
        c.device_to_host_bytes += std::mem::size_of::<f32>() as u64;
        c.syncs += 1;
    });
    tensor.into_scalar::<f32>()
}

/// Reads a tensor's values back, row-major (one sync point).
pub fn read_values<const D: usize>(tensor: Tensor<D>) -> anyhow::Result<Vec<f32>> {
    let values = tensor
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("reading values back from the device: {e:?}"))?;
    let bytes = (values.len() * std::mem::size_of::<f32>()) as u64;
    count(|c| {
        c.device_to_host_bytes += bytes;
        c.syncs += 1;
    });
    Ok(values)
}

/// Per-iteration transfer figures of an optimisation run, for `metrics.json` and the log.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationTransfers {
    /// Iterations measured.
    pub iterations: usize,
    /// Mean bytes uploaded per iteration.
    pub host_to_device_bytes: f64,
    /// Mean bytes read back per iteration.
    pub device_to_host_bytes: f64,
    /// Mean uploads per iteration.
    pub uploads: f64,
    /// Mean sync points per iteration.
    pub syncs: f64,
}

impl IterationTransfers {
    /// The mean of `total` over `iterations`.
    pub fn mean(total: &TransferCounts, iterations: usize) -> Self {
        let n = iterations.max(1) as f64;
        Self {
            iterations,
            host_to_device_bytes: total.host_to_device_bytes as f64 / n,
            device_to_host_bytes: total.device_to_host_bytes as f64 / n,
            uploads: total.uploads as f64 / n,
            syncs: total.syncs as f64 / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uploads_and_readbacks_are_counted_in_bytes_and_syncs() {
        let device = Device::flex();
        let before = counts();
        let t = upload(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [2, 3], &device);
        let i = upload_indices(vec![0, 1], &device);
        let picked = t.select(0, i);
        assert_eq!(read_values(picked.clone()).unwrap().len(), 6);
        let sum = read_scalar(picked.sum());
        assert_eq!(sum, 21.0);
        let spent = counts().since(&before);
        assert_eq!(
            spent,
            TransferCounts {
                host_to_device_bytes: 6 * 4 + 2 * 4,
                device_to_host_bytes: 6 * 4 + 4,
                uploads: 2,
                syncs: 2,
            }
        );
        let mean = IterationTransfers::mean(&spent, 2);
        assert_eq!(mean.syncs, 1.0);
        assert_eq!(mean.host_to_device_bytes, 16.0);
    }

    #[test]
    fn counts_are_per_thread() {
        let before = counts();
        std::thread::spawn(|| {
            let device = Device::flex();
            let _ = upload(vec![0.0; 1000], [1000], &device);
        })
        .join()
        .unwrap();
        assert_eq!(counts().since(&before), TransferCounts::default());
    }
}
