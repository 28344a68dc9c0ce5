//! A pool of storage buffers that reuses freed allocations by size class.
//!
//! Buffers are handed out as [`PooledBuf`]s; dropping the last reference returns the buffer
//! to the pool's free list for its class instead of destroying it. Reuse is safe without
//! fences because every use goes through one queue in submission order, and wgpu inserts the
//! barriers between passes that read a buffer and later passes that overwrite it.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::{Rc, Weak};

/// Counters for tests and diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Buffers created on the device since the pool was made.
    pub allocations: u64,
    /// Requests served from a free list.
    pub reuses: u64,
    /// Bytes in buffers currently handed out.
    pub live_bytes: u64,
    /// Bytes in buffers waiting on free lists.
    pub free_bytes: u64,
    /// The most `live_bytes` has been since the pool was made or last trimmed: the tensor
    /// memory a computation needed, without the free lists' size-class fragmentation.
    pub peak_live_bytes: u64,
    /// The largest single buffer handed out since the pool was made or last trimmed (its
    /// size class): what must fit the adapter's storage-binding limit.
    pub largest_bytes: u64,
}

pub struct Pool {
    device: wgpu::Device,
    free: RefCell<HashMap<u64, Vec<wgpu::Buffer>>>,
    stats: Cell<PoolStats>,
}

/// A pooled storage buffer; returns to its pool when dropped.
pub struct PooledBuf {
    buf: Option<wgpu::Buffer>,
    class: u64,
    pool: Weak<Pool>,
}

/// The allocation size for a request of `bytes`: at most 25% above it (four classes per
/// power of two), at least 16 bytes so that every buffer can be bound as `array<vec4<f32>>`.
pub fn size_class(bytes: u64) -> u64 {
    let b = bytes.clamp(16, 1 << 62);
    if b <= 64 {
        return b.div_ceil(16) * 16;
    }
    let step = 1u64 << (63 - b.leading_zeros() - 2);
    b.div_ceil(step) * step
}

impl Pool {
    pub fn new(device: wgpu::Device) -> Rc<Pool> {
        Rc::new(Pool {
            device,
            free: RefCell::new(HashMap::new()),
            stats: Cell::new(PoolStats::default()),
        })
    }

    pub fn stats(&self) -> PoolStats {
        self.stats.get()
    }

    /// A buffer of at least `bytes` bytes with undefined contents.
    pub fn alloc(self: &Rc<Self>, bytes: u64) -> PooledBuf {
        let class = size_class(bytes);
        let mut s = self.stats.get();
        let reused = self.free.borrow_mut().get_mut(&class).and_then(|v| v.pop());
        let buf = match reused {
            Some(b) => {
                s.reuses += 1;
                s.free_bytes -= class;
                b
            }
            None => {
                s.allocations += 1;
                self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("nn tensor"),
                    size: class,
                    usage: crate::gpu::storage_usage(),
                    mapped_at_creation: false,
                })
            }
        };
        s.live_bytes += class;
        s.peak_live_bytes = s.peak_live_bytes.max(s.live_bytes);
        s.largest_bytes = s.largest_bytes.max(class);
        self.stats.set(s);
        PooledBuf {
            buf: Some(buf),
            class,
            pool: Rc::downgrade(self),
        }
    }

    /// Destroys every buffer on the free lists; the live peak restarts from the live bytes
    /// and the largest buffer from zero.
    pub fn trim(&self) {
        let mut s = self.stats.get();
        s.peak_live_bytes = s.live_bytes;
        s.largest_bytes = 0;
        for (_, v) in self.free.borrow_mut().drain() {
            for b in v {
                b.destroy();
            }
        }
        s.free_bytes = 0;
        self.stats.set(s);
    }

    fn give_back(&self, class: u64, buf: wgpu::Buffer) {
        let mut s = self.stats.get();
        s.live_bytes -= class;
        s.free_bytes += class;
        self.stats.set(s);
        self.free.borrow_mut().entry(class).or_default().push(buf);
    }
}

impl PooledBuf {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("buffer present until drop")
    }

    /// Allocated size in bytes (the size class, not the requested size).
    pub fn size(&self) -> u64 {
        self.class
    }
}

impl Drop for PooledBuf {
    fn drop(&mut self) {
        if let (Some(buf), Some(pool)) = (self.buf.take(), self.pool.upgrade()) {
            pool.give_back(self.class, buf);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn size_classes_bound_waste() {
        for b in [
            1u64,
            15,
            16,
            17,
            63,
            64,
            65,
            100,
            1000,
            4097,
            1 << 20,
            (1 << 20) + 1,
        ] {
            let c = size_class(b);
            assert!(c >= b && c >= 16 && c.is_multiple_of(16), "{b} -> {c}");
            assert!(b < 64 || c * 4 <= b * 5 + 64, "{b} -> {c} wastes too much");
        }
        assert_eq!(size_class(1000), size_class(1010));
    }
}
