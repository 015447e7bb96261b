//! The durable store: one redb file in the data directory.
//!
//! Tables:
//! - `scenes`: content hash → scene description bytes;
//! - `jobs`: job id → [`JobRecord`] as JSON;
//! - `tiles`: (job, tile) → merged pass count (u32 LE) + the tile's
//!   accumulated sums, packed (see [`pack`]) — the tile's state and its sums
//!   in one value, so a merge is one write;
//! - `pending`: (job, tile, pass) → packed sums of a pass that arrived before
//!   its predecessors and waits for its in-order merge;
//! - `scene_owners`: (scene hash, tenant) → (): who may use a scene (a
//!   tenant sees only the scenes it uploaded; the bytes are stored once);
//! - `scene_sizes`: content hash → the scene's length in bytes, so the
//!   per-tenant quota accounting never reads a blob (filled on open for
//!   scenes stored before it existed);
//! - `meta`: counters (next job id).
//!
//! Queued/leased task states are not stored: a task is done iff its pass is
//! merged or pending, so a restart re-queues every other task, leased ones
//! included. Every commit is `Durability::Immediate` (fsync'd).

use std::path::{Path, PathBuf};

use farm_core::{ENCODED_PIXEL_BYTES, TileSums};
use redb::{Database, ReadableDatabase, ReadableTable, ReadableTableMetadata, TableDefinition};
use thiserror::Error;

use crate::job::{JobId, JobRecord};

const SCENES: TableDefinition<&str, &[u8]> = TableDefinition::new("scenes");
const JOBS: TableDefinition<u64, &[u8]> = TableDefinition::new("jobs");
const TILES: TableDefinition<(u64, u32), &[u8]> = TableDefinition::new("tiles");
const PENDING: TableDefinition<(u64, u32, u32), &[u8]> = TableDefinition::new("pending");
const META: TableDefinition<&str, u64> = TableDefinition::new("meta");
const SCENE_OWNERS: TableDefinition<(&str, &str), ()> = TableDefinition::new("scene_owners");
const SCENE_SIZES: TableDefinition<&str, u64> = TableDefinition::new("scene_sizes");

const NEXT_JOB_ID: &str = "next_job_id";

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] redb::Error),
    #[error("cannot create data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error("corrupt store: {0}")]
    Corrupt(String),
}

macro_rules! from_redb {
    ($($t:ty),*) => {$(
        impl From<$t> for StoreError {
            fn from(e: $t) -> Self {
                StoreError::Db(e.into())
            }
        }
    )*};
}
from_redb!(
    redb::DatabaseError,
    redb::TransactionError,
    redb::TableError,
    redb::StorageError,
    redb::CommitError
);

/// Everything a restarted coordinator resumes from.
pub struct Snapshot {
    /// Every job, in id order.
    pub jobs: Vec<JobRecord>,
    /// (job, tile, merged pass count, encoded accumulated sums).
    pub tiles: Vec<(JobId, u32, u32, Vec<u8>)>,
    /// (job, tile, pass) of every stored early pass.
    pub pending: Vec<(JobId, u32, u32)>,
}

pub struct Store {
    /// The one database file; redb serialises write transactions.
    db: Database,
    /// Where that file is, for its size in the metrics.
    path: PathBuf,
}

impl Store {
    /// Opens (or creates) `farm.redb` in `dir`.
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        std::fs::create_dir_all(dir).map_err(|source| StoreError::DataDir {
            path: dir.display().to_string(),
            source,
        })?;
        let path = dir.join("farm.redb");
        let db = Database::create(&path)?;
        let txn = db.begin_write()?;
        {
            txn.open_table(SCENES)?;
            txn.open_table(JOBS)?;
            txn.open_table(TILES)?;
            txn.open_table(PENDING)?;
            txn.open_table(META)?;
            txn.open_table(SCENE_OWNERS)?;
            fill_scene_sizes(&txn)?;
        }
        txn.commit()?;
        Ok(Store { db, path })
    }

    /// (tenant, scene bytes) of every scene a tenant owns, for the quota
    /// accounting of a coordinator that opens the store.
    pub fn scene_holdings(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let txn = self.db.begin_read()?;
        let owners = txn.open_table(SCENE_OWNERS)?;
        let sizes = txn.open_table(SCENE_SIZES)?;
        let mut out = Vec::new();
        for row in owners.iter()? {
            let (k, _) = row?;
            let (hash, tenant) = k.value();
            let size = sizes.get(hash)?.map(|v| v.value()).ok_or_else(|| {
                StoreError::Corrupt(format!("scene {hash} has an owner but no stored size"))
            })?;
            out.push((tenant.to_string(), size));
        }
        Ok(out)
    }

    /// Size of the store file in bytes.
    pub fn size_bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map_or(0, |m| m.len())
    }

    /// Whether the store answers a read (for `/readyz`).
    pub fn check(&self) -> Result<(), StoreError> {
        let txn = self.db.begin_read()?;
        txn.open_table(META)?;
        Ok(())
    }

    /// Whether `tenant` may use scene `hash`: it uploaded it, or the scene
    /// has no owner at all (stored before tenants existed) and the tenant
    /// is the default one.
    pub fn scene_visible(&self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        let txn = self.db.begin_read()?;
        let owners = txn.open_table(SCENE_OWNERS)?;
        if owners.get((hash, tenant))?.is_some() {
            return Ok(true);
        }
        let unowned = owners
            .range((hash, "")..)?
            .next()
            .transpose()?
            .is_none_or(|(k, _)| k.value().0 != hash);
        Ok(unowned && tenant == crate::auth::Tenant::default().as_str() && self.has_scene(hash)?)
    }

    pub fn load(&self) -> Result<Snapshot, StoreError> {
        let txn = self.db.begin_read()?;
        let mut jobs = Vec::new();
        for row in txn.open_table(JOBS)?.iter()? {
            let (_, v) = row?;
            let record: JobRecord = serde_json::from_slice(v.value())
                .map_err(|e| StoreError::Corrupt(format!("job record: {e}")))?;
            jobs.push(record);
        }
        let mut tiles = Vec::new();
        for row in txn.open_table(TILES)?.iter()? {
            let (k, v) = row?;
            let (job, tile) = k.value();
            let (merged, sums) = split_tile_value(v.value())?;
            tiles.push((JobId(job), tile, merged, unpack(sums)?));
        }
        let mut pending = Vec::new();
        for row in txn.open_table(PENDING)?.iter()? {
            let (k, _) = row?;
            let (job, tile, pass) = k.value();
            pending.push((JobId(job), tile, pass));
        }
        Ok(Snapshot {
            jobs,
            tiles,
            pending,
        })
    }

    pub fn scene(&self, hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let txn = self.db.begin_read()?;
        let table = txn.open_table(SCENES)?;
        Ok(table.get(hash)?.map(|v| v.value().to_vec()))
    }

    pub fn has_scene(&self, hash: &str) -> Result<bool, StoreError> {
        let txn = self.db.begin_read()?;
        let table = txn.open_table(SCENES)?;
        Ok(table.get(hash)?.is_some())
    }

    /// Starts the one write transaction of a batch.
    pub fn write(&self) -> Result<StoreTxn, StoreError> {
        Ok(StoreTxn {
            txn: self.db.begin_write()?,
        })
    }
}

/// Records the size of every stored scene that has none yet (stores written
/// before sizes were kept). Both tables stay the same length afterwards, so
/// an open reads no blob unless there is something to fill.
fn fill_scene_sizes(txn: &redb::WriteTransaction) -> Result<(), StoreError> {
    let scenes = txn.open_table(SCENES)?;
    let mut sizes = txn.open_table(SCENE_SIZES)?;
    if scenes.len()? == sizes.len()? {
        return Ok(());
    }
    let mut filled = 0u64;
    for row in scenes.iter()? {
        let (k, v) = row?;
        if sizes.get(k.value())?.is_none() {
            sizes.insert(k.value(), v.value().len() as u64)?;
            filled += 1;
        }
    }
    tracing::info!(
        scenes = filled,
        "recorded the sizes of scenes stored before sizes were kept"
    );
    Ok(())
}

fn split_tile_value(v: &[u8]) -> Result<(u32, &[u8]), StoreError> {
    if v.len() < 4 {
        return Err(StoreError::Corrupt(
            "tile value shorter than 4 bytes".into(),
        ));
    }
    let merged = u32::from_le_bytes(v[..4].try_into().expect("4 bytes"));
    Ok((merged, &v[4..]))
}

/// A write transaction with the store's typed operations. Dropped without
/// [`commit`](Self::commit), nothing is written.
pub struct StoreTxn {
    /// The redb transaction everything of the batch goes into.
    txn: redb::WriteTransaction,
}

impl StoreTxn {
    pub fn put_scene(&mut self, hash: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let mut t = self.txn.open_table(SCENES)?;
        if t.get(hash)?.is_none() {
            t.insert(hash, bytes)?;
            self.txn
                .open_table(SCENE_SIZES)?
                .insert(hash, bytes.len() as u64)?;
        }
        Ok(())
    }

    /// Lets `tenant` use the stored scene `hash`.
    pub fn add_scene_owner(&mut self, hash: &str, tenant: &str) -> Result<(), StoreError> {
        self.txn
            .open_table(SCENE_OWNERS)?
            .insert((hash, tenant), ())?;
        Ok(())
    }

    /// Whether `tenant` owns scene `hash`.
    pub fn owns_scene(&self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        Ok(self
            .txn
            .open_table(SCENE_OWNERS)?
            .get((hash, tenant))?
            .is_some())
    }

    /// Takes scene `hash` away from `tenant`; whether it owned it.
    pub fn remove_scene_owner(&mut self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        Ok(self
            .txn
            .open_table(SCENE_OWNERS)?
            .remove((hash, tenant))?
            .is_some())
    }

    /// Whether any tenant owns scene `hash`.
    pub fn scene_has_owners(&self, hash: &str) -> Result<bool, StoreError> {
        let owners = self.txn.open_table(SCENE_OWNERS)?;
        let first = owners.range((hash, "")..)?.next().transpose()?;
        Ok(first.is_some_and(|(k, _)| k.value().0 == hash))
    }

    /// The stored scene's length in bytes, without reading it.
    pub fn scene_size(&self, hash: &str) -> Result<Option<u64>, StoreError> {
        Ok(self
            .txn
            .open_table(SCENE_SIZES)?
            .get(hash)?
            .map(|v| v.value()))
    }

    /// Removes scene `hash`'s bytes (its owners are the caller's business).
    pub fn delete_scene(&mut self, hash: &str) -> Result<(), StoreError> {
        self.txn.open_table(SCENES)?.remove(hash)?;
        self.txn.open_table(SCENE_SIZES)?.remove(hash)?;
        Ok(())
    }

    /// Allocates the next job id.
    pub fn next_job_id(&mut self) -> Result<JobId, StoreError> {
        let mut t = self.txn.open_table(META)?;
        let next = t.get(NEXT_JOB_ID)?.map(|v| v.value()).unwrap_or(1);
        t.insert(NEXT_JOB_ID, next + 1)?;
        Ok(JobId(next))
    }

    pub fn job(&self, id: JobId) -> Result<Option<JobRecord>, StoreError> {
        let t = self.txn.open_table(JOBS)?;
        let Some(v) = t.get(id.0)? else {
            return Ok(None);
        };
        serde_json::from_slice(v.value())
            .map(Some)
            .map_err(|e| StoreError::Corrupt(format!("job record: {e}")))
    }

    pub fn put_job(&mut self, job: &JobRecord) -> Result<(), StoreError> {
        let json = serde_json::to_vec(job).expect("job records serialise");
        self.txn
            .open_table(JOBS)?
            .insert(job.id.0, json.as_slice())?;
        Ok(())
    }

    /// Removes the job and all its sums.
    pub fn delete_job(&mut self, id: JobId) -> Result<(), StoreError> {
        self.txn.open_table(JOBS)?.remove(id.0)?;
        self.txn
            .open_table(TILES)?
            .retain_in((id.0, 0)..=(id.0, u32::MAX), |_, _| false)?;
        self.txn
            .open_table(PENDING)?
            .retain_in((id.0, 0, 0)..=(id.0, u32::MAX, u32::MAX), |_, _| false)?;
        Ok(())
    }

    /// The tile's state: `merged` passes merged in order, their sum `sums`.
    pub fn put_tile(
        &mut self,
        job: JobId,
        tile: u32,
        merged: u32,
        sums: &TileSums,
    ) -> Result<(), StoreError> {
        let mut value = Vec::with_capacity(4 + sums.pixels().len() * 32);
        value.extend_from_slice(&merged.to_le_bytes());
        pack(sums, &mut value);
        self.txn
            .open_table(TILES)?
            .insert((job.0, tile), value.as_slice())?;
        Ok(())
    }

    pub fn put_pending(
        &mut self,
        job: JobId,
        tile: u32,
        pass: u32,
        sums: &TileSums,
    ) -> Result<(), StoreError> {
        let mut value = Vec::with_capacity(sums.pixels().len() * 32);
        pack(sums, &mut value);
        self.txn
            .open_table(PENDING)?
            .insert((job.0, tile, pass), value.as_slice())?;
        Ok(())
    }

    /// Removes and returns a stored early pass, in `TileSums::encode` form.
    pub fn take_pending(
        &mut self,
        job: JobId,
        tile: u32,
        pass: u32,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        let mut t = self.txn.open_table(PENDING)?;
        let v = t.remove((job.0, tile, pass))?;
        v.map(|v| unpack(v.value())).transpose()
    }

    /// Makes everything of this transaction durable (fsync) at once.
    pub fn commit(self) -> Result<(), StoreError> {
        self.txn.commit()?;
        Ok(())
    }
}

/// Packs sums for the store: per pixel one byte `w`, the width in bytes of
/// its largest sum, then its four sums (R, G, B, luminance²) as `w`
/// little-endian bytes each, then the count as u32. The i128 sums are far
/// from full, so a pixel takes about 33 bytes instead of the wire format's
/// 68: the store writes half as many bytes per merge.
pub fn pack(sums: &TileSums, out: &mut Vec<u8>) {
    for p in sums.pixels() {
        let words = [p.rgb[0], p.rgb[1], p.rgb[2], p.lum2];
        let widest = words.iter().fold(0u128, |m, &v| m | v as u128);
        let w = 16 - (widest.leading_zeros() / 8) as usize;
        out.push(w as u8);
        for v in words {
            out.extend_from_slice(&v.to_le_bytes()[..w]);
        }
        out.extend_from_slice(&p.count.to_le_bytes());
    }
}

/// Inverse of [`pack`], into the `TileSums::encode` format.
pub fn unpack(mut bytes: &[u8]) -> Result<Vec<u8>, StoreError> {
    let truncated = || StoreError::Corrupt("truncated packed sums".into());
    let mut out = Vec::with_capacity(bytes.len() * 2 + ENCODED_PIXEL_BYTES);
    while let Some((&w, rest)) = bytes.split_first() {
        let w = w as usize;
        if w > 16 {
            return Err(StoreError::Corrupt(format!("packed width {w} > 16")));
        }
        if rest.len() < 4 * w + 4 {
            return Err(truncated());
        }
        for k in 0..4 {
            let mut word = [0u8; 16];
            word[..w].copy_from_slice(&rest[k * w..(k + 1) * w]);
            out.extend_from_slice(&word);
        }
        out.extend_from_slice(&rest[4 * w..4 * w + 4]);
        bytes = &rest[4 * w + 4..];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use farm_core::TileRect;

    fn sample_sums(rect: TileRect) -> TileSums {
        let mut bytes = Vec::new();
        for i in 0..rect.pixel_count() as i128 {
            for v in [i << 47, 3, 0, (i * i) << 40] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&(i as u32 * 7).to_le_bytes());
        }
        TileSums::decode(rect, &bytes).unwrap()
    }

    #[test]
    fn packing_round_trips_and_halves_the_size() {
        let rect = TileRect::new(0, 0, 9, 5).unwrap();
        let sums = sample_sums(rect);
        let mut packed = Vec::new();
        pack(&sums, &mut packed);
        assert!(packed.len() < sums.encode().len() * 2 / 3);
        assert_eq!(unpack(&packed).unwrap(), sums.encode());
        assert!(unpack(&packed[..packed.len() - 1]).is_err());
    }

    #[test]
    fn a_scene_is_visible_to_its_uploaders_only() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut txn = store.write().unwrap();
        txn.put_scene("h1", b"{}").unwrap();
        txn.add_scene_owner("h1", "alice").unwrap();
        txn.put_scene("h2", b"{}").unwrap();
        txn.put_scene("h10", b"{}").unwrap();
        txn.add_scene_owner("h10", "bob").unwrap();
        txn.commit().unwrap();
        assert!(store.scene_visible("h1", "alice").unwrap());
        assert!(!store.scene_visible("h1", "bob").unwrap());
        assert!(!store.scene_visible("h1", "default").unwrap());
        // Stored before tenants existed: the default tenant's.
        assert!(store.scene_visible("h2", "default").unwrap());
        assert!(!store.scene_visible("h2", "alice").unwrap());
        assert!(!store.scene_visible("missing", "default").unwrap());
    }

    #[test]
    fn scene_holdings_count_each_owner_and_survive_reopening() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = Store::open(dir.path()).unwrap();
            let mut txn = store.write().unwrap();
            txn.put_scene("h1", b"12345").unwrap();
            txn.add_scene_owner("h1", "alice").unwrap();
            txn.add_scene_owner("h1", "bob").unwrap();
            txn.put_scene("h2", b"123").unwrap();
            txn.add_scene_owner("h2", "alice").unwrap();
            txn.commit().unwrap();
        }
        let store = Store::open(dir.path()).unwrap();
        let mut held = store.scene_holdings().unwrap();
        held.sort();
        assert_eq!(
            held,
            vec![("alice".into(), 3), ("alice".into(), 5), ("bob".into(), 5)]
        );
        let mut txn = store.write().unwrap();
        assert!(txn.remove_scene_owner("h1", "alice").unwrap());
        assert!(!txn.remove_scene_owner("h1", "alice").unwrap());
        assert!(txn.scene_has_owners("h1").unwrap());
        assert!(txn.remove_scene_owner("h1", "bob").unwrap());
        assert!(!txn.scene_has_owners("h1").unwrap());
        assert_eq!(txn.scene_size("h1").unwrap(), Some(5));
        txn.delete_scene("h1").unwrap();
        assert_eq!(txn.scene_size("h1").unwrap(), None);
        txn.commit().unwrap();
        assert!(!store.has_scene("h1").unwrap());
        assert_eq!(store.scene_holdings().unwrap(), vec![("alice".into(), 3)]);
    }

    #[test]
    fn sizes_of_scenes_stored_before_sizes_were_kept_are_filled_on_open() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = Store::open(dir.path()).unwrap();
            let mut txn = store.write().unwrap();
            txn.put_scene("old", b"1234567").unwrap();
            txn.add_scene_owner("old", "alice").unwrap();
            // What an older build left: the blob, no size.
            txn.txn
                .open_table(SCENE_SIZES)
                .unwrap()
                .remove("old")
                .unwrap();
            txn.commit().unwrap();
        }
        let store = Store::open(dir.path()).unwrap();
        assert_eq!(store.scene_holdings().unwrap(), vec![("alice".into(), 7)]);
    }

    #[test]
    fn committed_tiles_survive_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let sums = sample_sums(TileRect::new(0, 0, 4, 4).unwrap());
        {
            let store = Store::open(dir.path()).unwrap();
            let mut txn = store.write().unwrap();
            txn.put_tile(JobId(7), 3, 2, &sums).unwrap();
            txn.put_pending(JobId(7), 3, 5, &sums).unwrap();
            txn.commit().unwrap();
            let mut dropped = store.write().unwrap();
            dropped.put_tile(JobId(7), 4, 1, &sums).unwrap();
            drop(dropped);
        }
        let store = Store::open(dir.path()).unwrap();
        let snap = store.load().unwrap();
        assert_eq!(snap.tiles, vec![(JobId(7), 3, 2, sums.encode())]);
        assert_eq!(snap.pending, vec![(JobId(7), 3, 5)]);
    }
}
