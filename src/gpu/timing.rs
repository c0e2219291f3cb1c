//! Device-side timing with timestamp queries, where the adapter has them.

use crate::gpu::{Gpu, Recorder};
use crate::{Error, Result};

/// A set of timestamp slots; [`Timer::mark`] records "now" on the device into a slot.
pub struct Timer {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    slots: u32,
    period_ns: f32,
}

impl Gpu {
    /// A timer with `slots` timestamps, or `None` when the device has no timestamp queries.
    pub fn timer(&self, slots: u32) -> Option<Timer> {
        if !self.caps().timestamps || slots == 0 {
            return None;
        }
        let set = self.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("aegis timer"),
            ty: wgpu::QueryType::Timestamp,
            count: slots,
        });
        let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("aegis timer resolve"),
            size: 8 * slots as u64,
            usage: wgpu::BufferUsages::QUERY_RESOLVE
                | wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(Timer {
            set,
            resolve,
            slots,
            period_ns: self.queue.get_timestamp_period(),
        })
    }
}

impl Timer {
    /// Record the device time into `slot` at this point of the recording.
    pub fn mark(&self, r: &mut Recorder<'_>, slot: u32) {
        // An empty pass that writes its start time: works without the
        // inside-encoder timestamp feature.
        let _pass = r
            .encoder()
            .begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("timestamp"),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: &self.set,
                    beginning_of_pass_write_index: Some(slot),
                    end_of_pass_write_index: None,
                }),
            });
    }

    /// Resolve every slot after the recording `r` has marked them; call before `r.submit()`.
    pub fn resolve(&self, r: &mut Recorder<'_>) {
        r.encoder()
            .resolve_query_set(&self.set, 0..self.slots, &self.resolve, 0);
    }

    /// Nanoseconds from slot 0 to each slot (after the recording was submitted).
    pub fn read_ns(&self, gpu: &Gpu) -> Result<Vec<f64>> {
        let t = crate::gpu::Tensor::from_raw(self.resolve.clone(), &[2 * self.slots as usize]);
        let raw: Vec<u32> = gpu.read(&t)?;
        let ticks: Vec<u64> = raw
            .chunks(2)
            .map(|w| w[0] as u64 | ((w[1] as u64) << 32))
            .collect();
        let t0 = *ticks
            .first()
            .ok_or_else(|| Error::Invalid("timer has no slots".into()))?;
        Ok(ticks
            .iter()
            .map(|&t| t.wrapping_sub(t0) as i64 as f64 * self.period_ns as f64)
            .collect())
    }
}
