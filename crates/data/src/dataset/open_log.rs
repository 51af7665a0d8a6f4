//! Open logs: a bounded LRU of memory-mapped readers shared by worker threads, each with the
//! radar scans decoded so far.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use stalefusion_logs::LogReader;
use stalefusion_logs::types::RadarScan;

use super::scan::LogMeta;
use crate::error::Result;

/// An open log: its reader and the radar scans decoded so far. Radar scans are small and
/// every sample reads a second of them, so they are decoded once per open log (a 20 s segment
/// of the default rig holds about 2.5 MB of radar points).
pub(super) struct OpenLog {
    pub(super) reader: LogReader,
    /// Per radar (in `LogMeta::radars` order), per scan index: the decoded scan or why not.
    pub(super) radar: Vec<Vec<ScanSlot>>,
}

/// A radar scan decoded on first use, or why it does not decode.
pub(super) type ScanSlot = OnceLock<std::result::Result<Arc<RadarScan>, String>>;

impl OpenLog {
    pub(super) fn new(reader: LogReader, meta: &LogMeta) -> Self {
        let radar = meta
            .radars
            .iter()
            .map(|r| {
                (0..reader.radar_scans(&r.name).len())
                    .map(|_| OnceLock::new())
                    .collect()
            })
            .collect();
        Self { reader, radar }
    }

    /// Scan `index` of radar `radar`, decoded on first use.
    pub(super) fn radar_scan(
        &self,
        meta: &LogMeta,
        radar: usize,
        index: usize,
    ) -> std::result::Result<Arc<RadarScan>, String> {
        let Some(slot) = self.radar.get(radar).and_then(|v| v.get(index)) else {
            return Err(format!("no radar scan #{index} of radar #{radar}"));
        };
        slot.get_or_init(|| {
            let e = self.reader.radar_scans(&meta.radars[radar].name)[index];
            self.reader
                .radar_scan(&e)
                .map(Arc::new)
                .map_err(|err| err.to_string())
        })
        .clone()
    }
}

/// A bounded LRU of open logs, shared by worker threads.
pub(super) struct Readers {
    pub(super) capacity: usize,
    pub(super) open: Mutex<VecDeque<(u32, Arc<OpenLog>)>>,
    pub(super) opened: AtomicUsize,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Readers {
    pub(super) fn get(&self, log: u32, meta: &LogMeta) -> Result<Arc<OpenLog>> {
        {
            let mut open = lock(&self.open);
            if let Some(pos) = open.iter().position(|(i, _)| *i == log)
                && let Some(hit) = open.remove(pos)
            {
                let r = hit.1.clone();
                open.push_front(hit);
                return Ok(r);
            }
        }
        // Open outside the lock: other threads keep using the open logs meanwhile.
        let r = Arc::new(OpenLog::new(LogReader::open(&meta.path)?, meta));
        self.opened.fetch_add(1, Ordering::Relaxed);
        let mut open = lock(&self.open);
        // Another thread may have opened the same log meanwhile: keep one.
        if let Some(pos) = open.iter().position(|(i, _)| *i == log)
            && let Some(hit) = open.remove(pos)
        {
            let r = hit.1.clone();
            open.push_front(hit);
            return Ok(r);
        }
        open.push_front((log, r.clone()));
        open.truncate(self.capacity.max(1));
        Ok(r)
    }
}
