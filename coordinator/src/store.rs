//! The durable store: one redb file in the data directory.
//!
//! Tables:
//! - `scenes`: content hash → scene description bytes;
//! - `jobs`: job id → [`JobRecord`] as JSON;
//! - `tiles`: (job, tile) → merged pass count (u32 LE) + the tile's
//!   accumulated sums, packed (see [`pack`]) — the tile's state and its sums
//!   in one value, so a merge is one write;
//! - `pending`: (job, tile, first pass) → packed sums of a result that
//!   arrived before its predecessors and waits for its in-order merge;
//! - `pending_passes`: (job, tile, first pass) → how many consecutive
//!   passes that result covers (u32), when more than one (a lease may
//!   cover several passes of a tile; no row: one pass, as every result
//!   was before leases grew);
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
//!
//! Tile sums live here only: the scheduler reads a tile when it merges into
//! it, and an image is read a row of tiles at a time from one read
//! transaction ([`ImageSnapshot`]), so no job's sums stay in memory.
//!
//! A write that fails (a full disk, a file-size limit) makes redb fail
//! every later operation, reads included, until the database is reopened
//! (its `PreviousIo`). The store therefore reopens the file after a failed
//! commit, so that what is stored can still be read, and while the disk
//! stays full it refuses writes at once ([`StoreError::Full`]) and tries a
//! real one again at most every [`FULL_RETRY`].

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use farm_core::{TileRect, TileSums};
use redb::{Database, ReadableDatabase, ReadableTable, ReadableTableMetadata, TableDefinition};
use thiserror::Error;

use crate::job::{JobId, JobRecord};

const SCENES: TableDefinition<&str, &[u8]> = TableDefinition::new("scenes");
const JOBS: TableDefinition<u64, &[u8]> = TableDefinition::new("jobs");
const TILES: TableDefinition<(u64, u32), &[u8]> = TableDefinition::new("tiles");
const PENDING: TableDefinition<(u64, u32, u32), &[u8]> = TableDefinition::new("pending");
const PENDING_PASSES: TableDefinition<(u64, u32, u32), u32> =
    TableDefinition::new("pending_passes");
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
    /// The disk (or the file-size limit) has no room for the write: retry
    /// when space is freed. What is stored stays readable.
    #[error(
        "the store is full ({0}): no new work can be stored until space is freed; stored jobs and images can still be read"
    )]
    Full(String),
    /// The database is being reopened after a failed write.
    #[error("the store is being reopened after a failed write; retry shortly")]
    Reopening,
}

/// How long after a write failed for want of space writes are refused
/// without trying: each failure costs a reopen of the database.
const FULL_RETRY: Duration = Duration::from_secs(1);

/// Longest a reopen waits for readers of the failed database to let go.
const REOPEN_WAIT: Duration = Duration::from_secs(10);

/// redb's page cache. Its default is 1 GiB, which a busy store fills: the
/// tiles an image or a merge reads are cached by the kernel anyway.
const CACHE_BYTES: usize = 16 << 20;

impl StoreError {
    /// Whether the error says the disk or the file-size limit is full.
    fn is_full(&self) -> bool {
        let StoreError::Db(redb::Error::Io(e)) = self else {
            return matches!(self, StoreError::Full(_));
        };
        matches!(
            e.kind(),
            std::io::ErrorKind::StorageFull
                | std::io::ErrorKind::FileTooLarge
                | std::io::ErrorKind::QuotaExceeded
        )
    }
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

/// Everything a restarted coordinator resumes from, but the tiles' sums
/// (see [`Store::load`]).
pub struct Snapshot {
    /// Every job, in id order.
    pub jobs: Vec<JobRecord>,
    /// (job, tile, first pass, passes) of every stored early result.
    pub pending: Vec<(JobId, u32, u32, u32)>,
}

pub struct Store {
    /// The one database file; redb serialises write transactions. `None`
    /// while it is being reopened after a failed write.
    db: RwLock<Option<Arc<Database>>>,
    /// Where that file is, for its size in the metrics and for reopening.
    path: PathBuf,
    /// When a write last failed for want of space; cleared by a commit.
    full_since: Mutex<Option<Instant>>,
    /// Set when a transaction failed on I/O and was dropped: redb fails
    /// every operation after that until the database is reopened, which
    /// the next write does first.
    reopen_before_write: std::sync::atomic::AtomicBool,
}

fn open_db(path: &Path) -> Result<Database, StoreError> {
    Ok(Database::builder()
        .set_cache_size(CACHE_BYTES)
        .create(path)?)
}

impl Store {
    /// Opens (or creates) `farm.redb` in `dir`.
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        std::fs::create_dir_all(dir).map_err(|source| StoreError::DataDir {
            path: dir.display().to_string(),
            source,
        })?;
        let path = dir.join("farm.redb");
        let db = open_db(&path)?;
        let txn = db.begin_write()?;
        {
            txn.open_table(SCENES)?;
            txn.open_table(JOBS)?;
            txn.open_table(TILES)?;
            txn.open_table(PENDING)?;
            txn.open_table(PENDING_PASSES)?;
            txn.open_table(META)?;
            txn.open_table(SCENE_OWNERS)?;
            fill_scene_sizes(&txn)?;
        }
        txn.commit()?;
        Ok(Store {
            db: RwLock::new(Some(Arc::new(db))),
            path,
            full_since: Mutex::new(None),
            reopen_before_write: std::sync::atomic::AtomicBool::new(false),
        })
    }

    /// The open database.
    fn db(&self) -> Result<Arc<Database>, StoreError> {
        self.db
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or(StoreError::Reopening)
    }

    /// Whether a write failed for want of space and none has succeeded since.
    pub fn is_full(&self) -> bool {
        self.full_since
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some()
    }

    /// After a failed commit: remembers a full disk, and reopens the
    /// database, which redb leaves failing every operation after an I/O
    /// error. Called on the writer's thread, with no transaction open.
    fn write_failed(&self, e: &StoreError) {
        if e.is_full() {
            *self.full_since.lock().unwrap_or_else(|e| e.into_inner()) = Some(Instant::now());
            metrics::counter!("farm_store_full_total").increment(1);
        }
        self.reopen();
    }

    /// After a transaction whose operation failed on I/O, dropped without
    /// its commit: remembers a full disk, and has the next write reopen the
    /// database (it cannot be reopened while that transaction is alive).
    fn failed_in_transaction(&self, full: bool) {
        if full {
            *self.full_since.lock().unwrap_or_else(|e| e.into_inner()) = Some(Instant::now());
            metrics::counter!("farm_store_full_total").increment(1);
        }
        self.reopen_before_write
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Drops the database once its readers have let go (their reads fail
    /// after a write error anyway) and opens it again; redb recovers the
    /// last committed transaction. A reopen that fails leaves the store
    /// closed until the next write tries again.
    fn reopen(&self) {
        let mut slot = self.db.write().unwrap_or_else(|e| e.into_inner());
        if let Some(db) = slot.take() {
            let deadline = Instant::now() + REOPEN_WAIT;
            let mut db = db;
            loop {
                match Arc::try_unwrap(db) {
                    Ok(db) => {
                        drop(db);
                        break;
                    }
                    Err(still_shared) if Instant::now() < deadline => {
                        db = still_shared;
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    Err(still_shared) => {
                        tracing::error!(
                            "readers still hold the failed store after {REOPEN_WAIT:?}; reopening later"
                        );
                        *slot = Some(still_shared);
                        return;
                    }
                }
            }
        }
        match open_db(&self.path) {
            Ok(db) => {
                tracing::warn!(path = %self.path.display(), "store reopened after a failed write");
                *slot = Some(Arc::new(db));
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot reopen the store; retrying at the next write")
            }
        }
    }

    /// (tenant, scene bytes) of every scene a tenant owns, for the quota
    /// accounting of a coordinator that opens the store.
    pub fn scene_holdings(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let txn = self.db()?.begin_read()?;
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
        let txn = self.db()?.begin_read()?;
        txn.open_table(META)?;
        Ok(())
    }

    /// Whether `tenant` may use scene `hash`: it uploaded it, or the scene
    /// has no owner at all (stored before tenants existed) and the tenant
    /// is the default one.
    pub fn scene_visible(&self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        let txn = self.db()?.begin_read()?;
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

    /// The jobs and early passes (the tiles are read by [`load_with`](Self::load_with)).
    pub fn load(&self) -> Result<Snapshot, StoreError> {
        self.load_with(|_, _, _| None, |_, _, _, _| {})
    }

    /// The jobs and early passes, and every tile's merged pass count and
    /// sums handed to `tile` one at a time, so that loading never holds
    /// more than one tile's sums. `rect_of` names a tile's rectangle (its
    /// job's grid), `None` for a tile of no known job (skipped).
    pub fn load_with(
        &self,
        mut rect_of: impl FnMut(JobId, u32, &[JobRecord]) -> Option<Result<TileRect, StoreError>>,
        mut tile: impl FnMut(JobId, u32, u32, TileSums),
    ) -> Result<Snapshot, StoreError> {
        let txn = self.db()?.begin_read()?;
        let mut jobs = Vec::new();
        for row in txn.open_table(JOBS)?.iter()? {
            let (_, v) = row?;
            let record: JobRecord = serde_json::from_slice(v.value())
                .map_err(|e| StoreError::Corrupt(format!("job record: {e}")))?;
            jobs.push(record);
        }
        for row in txn.open_table(TILES)?.iter()? {
            let (k, v) = row?;
            let (job, index) = k.value();
            let Some(rect) = rect_of(JobId(job), index, &jobs).transpose()? else {
                continue;
            };
            let (merged, packed) = split_tile_value(v.value())?;
            let sums = TileSums::unpack(rect, packed)
                .map_err(|e| StoreError::Corrupt(format!("job {job} tile {index}: {e}")))?;
            tile(JobId(job), index, merged, sums);
        }
        let mut pending = Vec::new();
        let spans = txn.open_table(PENDING_PASSES)?;
        for row in txn.open_table(PENDING)?.iter()? {
            let (k, _) = row?;
            let (job, tile, pass) = k.value();
            let passes = spans.get((job, tile, pass))?.map_or(1, |v| v.value());
            pending.push((JobId(job), tile, pass, passes));
        }
        Ok(Snapshot { jobs, pending })
    }

    /// A consistent view of the stored tiles for reading an image: later
    /// commits do not change what it reads.
    pub fn image_snapshot(&self) -> Result<ImageSnapshot, StoreError> {
        Ok(ImageSnapshot {
            txn: self.db()?.begin_read()?,
        })
    }

    pub fn scene(&self, hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let txn = self.db()?.begin_read()?;
        let table = txn.open_table(SCENES)?;
        Ok(table.get(hash)?.map(|v| v.value().to_vec()))
    }

    pub fn has_scene(&self, hash: &str) -> Result<bool, StoreError> {
        let txn = self.db()?.begin_read()?;
        let table = txn.open_table(SCENES)?;
        Ok(table.get(hash)?.is_some())
    }

    /// Starts the one write transaction of a batch. Refused at once while
    /// the disk was found full less than [`FULL_RETRY`] ago.
    pub fn write(&self) -> Result<StoreTxn<'_>, StoreError> {
        if self
            .reopen_before_write
            .swap(false, std::sync::atomic::Ordering::Relaxed)
        {
            self.reopen();
        }
        if let Some(since) = *self.full_since.lock().unwrap_or_else(|e| e.into_inner())
            && since.elapsed() < FULL_RETRY
        {
            return Err(StoreError::Full("a write failed moments ago".into()));
        }
        let db = match self.db() {
            Ok(db) => db,
            Err(_) => {
                // Closed by a reopen that failed: try again now.
                self.reopen();
                self.db()?
            }
        };
        let txn = db.begin_write().map_err(StoreError::from);
        // The reopen below waits for every holder of the database to let go.
        drop(db);
        match txn {
            Ok(txn) => Ok(StoreTxn {
                inner: Some(txn),
                store: self,
                failed: std::cell::Cell::new(None),
            }),
            Err(e) => {
                // A latched failure surfaces here as `PreviousIo`.
                self.write_failed(&e);
                Err(self.classify(e))
            }
        }
    }

    /// `e`, called [`StoreError::Full`] when the disk was found full.
    fn classify(&self, e: StoreError) -> StoreError {
        if e.is_full() || (self.is_full() && matches!(e, StoreError::Db(redb::Error::PreviousIo))) {
            StoreError::Full(e.to_string())
        } else {
            e
        }
    }
}

/// A read transaction over the tiles, held while an image is encoded.
pub struct ImageSnapshot {
    /// redb's snapshot isolation: what was committed when it began.
    txn: redb::ReadTransaction,
}

impl ImageSnapshot {
    /// Tile `tile` of `job` (rectangle `rect`), or `None` if nothing was
    /// merged into it yet.
    pub fn tile(
        &self,
        job: JobId,
        tile: u32,
        rect: TileRect,
    ) -> Result<Option<TileSums>, StoreError> {
        read_tile(&self.txn.open_table(TILES)?, job, tile, rect)
    }
}

/// Tile `tile` of `job` (rectangle `rect`) from the tiles table as a read
/// or a write transaction sees it; `None` if nothing was merged into it yet.
fn read_tile(
    table: &impl ReadableTable<(u64, u32), &'static [u8]>,
    job: JobId,
    tile: u32,
    rect: TileRect,
) -> Result<Option<TileSums>, StoreError> {
    let Some(v) = table.get((job.0, tile))? else {
        return Ok(None);
    };
    let (_, packed) = split_tile_value(v.value())?;
    TileSums::unpack(rect, packed)
        .map(Some)
        .map_err(|e| StoreError::Corrupt(format!("job {job} tile {tile}: {e}")))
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
pub struct StoreTxn<'a> {
    /// The redb transaction everything of the batch goes into (taken by
    /// the commit).
    inner: Option<redb::WriteTransaction>,
    /// Told when the commit fails (to reopen the database).
    store: &'a Store,
    /// Whether an operation failed on I/O (`Some(true)`: for want of
    /// space): redb then fails every later operation until the database
    /// is reopened, which the store does at its next write.
    failed: std::cell::Cell<Option<bool>>,
}

impl Drop for StoreTxn<'_> {
    fn drop(&mut self) {
        if let Some(full) = self.failed.get() {
            self.store.failed_in_transaction(full);
        }
    }
}

impl StoreTxn<'_> {
    fn txn(&self) -> &redb::WriteTransaction {
        self.inner
            .as_ref()
            .expect("a transaction is open until its commit")
    }

    /// `r`, noting an I/O failure for [`Drop`]; a full disk is called
    /// [`StoreError::Full`].
    fn note<T>(&self, r: Result<T, StoreError>) -> Result<T, StoreError> {
        r.map_err(|e| {
            let io = matches!(
                e,
                StoreError::Db(redb::Error::Io(_) | redb::Error::PreviousIo)
            );
            if io || e.is_full() {
                let full = e.is_full() || self.store.is_full();
                self.failed.set(Some(full));
                if full {
                    return StoreError::Full(e.to_string());
                }
            }
            e
        })
    }

    /// Tile `tile` of `job` as this transaction sees it (what a merge adds to).
    pub fn tile(
        &self,
        job: JobId,
        tile: u32,
        rect: TileRect,
    ) -> Result<Option<TileSums>, StoreError> {
        let r = (|| read_tile(&self.txn().open_table(TILES)?, job, tile, rect))();
        self.note(r)
    }

    pub fn put_scene(&mut self, hash: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            let mut t = self.txn().open_table(SCENES)?;
            if t.get(hash)?.is_none() {
                t.insert(hash, bytes)?;
                self.txn()
                    .open_table(SCENE_SIZES)?
                    .insert(hash, bytes.len() as u64)?;
            }
            Ok(())
        })();
        self.note(r)
    }

    /// Lets `tenant` use the stored scene `hash`.
    pub fn add_scene_owner(&mut self, hash: &str, tenant: &str) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            self.txn()
                .open_table(SCENE_OWNERS)?
                .insert((hash, tenant), ())?;
            Ok(())
        })();
        self.note(r)
    }

    /// Whether `tenant` owns scene `hash`.
    pub fn owns_scene(&self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        let r = (|| -> Result<bool, StoreError> {
            Ok(self
                .txn()
                .open_table(SCENE_OWNERS)?
                .get((hash, tenant))?
                .is_some())
        })();
        self.note(r)
    }

    /// Takes scene `hash` away from `tenant`; whether it owned it.
    pub fn remove_scene_owner(&mut self, hash: &str, tenant: &str) -> Result<bool, StoreError> {
        let r = (|| -> Result<bool, StoreError> {
            Ok(self
                .txn()
                .open_table(SCENE_OWNERS)?
                .remove((hash, tenant))?
                .is_some())
        })();
        self.note(r)
    }

    /// Whether any tenant owns scene `hash`.
    pub fn scene_has_owners(&self, hash: &str) -> Result<bool, StoreError> {
        let r = (|| -> Result<bool, StoreError> {
            let owners = self.txn().open_table(SCENE_OWNERS)?;
            let first = owners.range((hash, "")..)?.next().transpose()?;
            Ok(first.is_some_and(|(k, _)| k.value().0 == hash))
        })();
        self.note(r)
    }

    /// The stored scene's length in bytes, without reading it.
    pub fn scene_size(&self, hash: &str) -> Result<Option<u64>, StoreError> {
        let r = (|| -> Result<Option<u64>, StoreError> {
            Ok(self
                .txn()
                .open_table(SCENE_SIZES)?
                .get(hash)?
                .map(|v| v.value()))
        })();
        self.note(r)
    }

    /// Removes scene `hash`'s bytes (its owners are the caller's business).
    pub fn delete_scene(&mut self, hash: &str) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            self.txn().open_table(SCENES)?.remove(hash)?;
            self.txn().open_table(SCENE_SIZES)?.remove(hash)?;
            Ok(())
        })();
        self.note(r)
    }

    /// Allocates the next job id.
    pub fn next_job_id(&mut self) -> Result<JobId, StoreError> {
        let r = (|| -> Result<JobId, StoreError> {
            let mut t = self.txn().open_table(META)?;
            let next = t.get(NEXT_JOB_ID)?.map(|v| v.value()).unwrap_or(1);
            t.insert(NEXT_JOB_ID, next + 1)?;
            Ok(JobId(next))
        })();
        self.note(r)
    }

    pub fn job(&self, id: JobId) -> Result<Option<JobRecord>, StoreError> {
        let r = (|| -> Result<Option<JobRecord>, StoreError> {
            let t = self.txn().open_table(JOBS)?;
            let Some(v) = t.get(id.0)? else {
                return Ok(None);
            };
            serde_json::from_slice(v.value())
                .map(Some)
                .map_err(|e| StoreError::Corrupt(format!("job record: {e}")))
        })();
        self.note(r)
    }

    pub fn put_job(&mut self, job: &JobRecord) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            let json = serde_json::to_vec(job).expect("job records serialise");
            self.txn()
                .open_table(JOBS)?
                .insert(job.id.0, json.as_slice())?;
            Ok(())
        })();
        self.note(r)
    }

    /// Removes the job and all its sums.
    pub fn delete_job(&mut self, id: JobId) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            self.txn().open_table(JOBS)?.remove(id.0)?;
            self.txn()
                .open_table(TILES)?
                .retain_in((id.0, 0)..=(id.0, u32::MAX), |_, _| false)?;
            self.txn()
                .open_table(PENDING)?
                .retain_in((id.0, 0, 0)..=(id.0, u32::MAX, u32::MAX), |_, _| false)?;
            self.txn()
                .open_table(PENDING_PASSES)?
                .retain_in((id.0, 0, 0)..=(id.0, u32::MAX, u32::MAX), |_, _| false)?;
            Ok(())
        })();
        self.note(r)
    }

    /// The tile's state: `merged` passes merged in order, their sum `sums`.
    pub fn put_tile(
        &mut self,
        job: JobId,
        tile: u32,
        merged: u32,
        sums: &TileSums,
    ) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            let mut value = Vec::with_capacity(4 + sums.pixels().len() * 32);
            value.extend_from_slice(&merged.to_le_bytes());
            sums.pack_into(&mut value);
            self.txn()
                .open_table(TILES)?
                .insert((job.0, tile), value.as_slice())?;
            Ok(())
        })();
        self.note(r)
    }

    /// Stores a result of `passes` consecutive passes from `pass` that
    /// arrived before its predecessors.
    pub fn put_pending(
        &mut self,
        job: JobId,
        tile: u32,
        pass: u32,
        passes: u32,
        sums: &TileSums,
    ) -> Result<(), StoreError> {
        let r = (|| -> Result<(), StoreError> {
            let mut value = Vec::with_capacity(sums.pixels().len() * 32);
            sums.pack_into(&mut value);
            self.txn()
                .open_table(PENDING)?
                .insert((job.0, tile, pass), value.as_slice())?;
            if passes > 1 {
                self.txn()
                    .open_table(PENDING_PASSES)?
                    .insert((job.0, tile, pass), passes)?;
            }
            Ok(())
        })();
        self.note(r)
    }

    /// Removes and returns a stored early pass of the tile `rect`.
    pub fn take_pending(
        &mut self,
        job: JobId,
        tile: u32,
        rect: TileRect,
        pass: u32,
    ) -> Result<Option<TileSums>, StoreError> {
        let r = (|| -> Result<Option<TileSums>, StoreError> {
            self.txn()
                .open_table(PENDING_PASSES)?
                .remove((job.0, tile, pass))?;
            let mut t = self.txn().open_table(PENDING)?;
            let v = t.remove((job.0, tile, pass))?;
            v.map(|v| {
                TileSums::unpack(rect, v.value()).map_err(|e| {
                    StoreError::Corrupt(format!("job {job} tile {tile} pass {pass}: {e}"))
                })
            })
            .transpose()
        })();
        self.note(r)
    }

    /// Makes everything of this transaction durable (fsync) at once. A
    /// failed commit stored nothing of it; the store reopens its database.
    pub fn commit(mut self) -> Result<(), StoreError> {
        let store = self.store;
        // What failed before the commit is reported by `drop`, not here.
        let txn = self.inner.take().expect("a transaction commits once");
        if self.failed.get().is_some() {
            drop(txn);
            return Err(StoreError::Corrupt(
                "an operation of this transaction failed; nothing was written".into(),
            ));
        }
        match txn.commit() {
            Ok(()) => {
                *store.full_since.lock().unwrap_or_else(|e| e.into_inner()) = None;
                Ok(())
            }
            Err(e) => {
                let e = StoreError::from(e);
                tracing::error!(error = %e, "store commit failed");
                store.write_failed(&e);
                Err(store.classify(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use farm_core::TileRect;

    /// Sums of several widths, so the packed encoding is exercised.
    fn sample_sums(rect: TileRect) -> TileSums {
        let pixels = (0..rect.pixel_count() as i128)
            .map(|i| farm_core::PixelSums {
                rgb: [i << 47, 3, 0],
                lum2: (i * i) << 40,
                count: i as u32 * 7,
            })
            .collect();
        TileSums::from_pixels(rect, pixels).unwrap()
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
            txn.txn()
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
            txn.put_pending(JobId(7), 3, 5, 1, &sums).unwrap();
            txn.put_pending(JobId(7), 3, 9, 4, &sums).unwrap();
            txn.commit().unwrap();
            let mut dropped = store.write().unwrap();
            dropped.put_tile(JobId(7), 4, 1, &sums).unwrap();
            drop(dropped);
        }
        let store = Store::open(dir.path()).unwrap();
        let rect = sums.rect();
        let mut tiles = Vec::new();
        let snap = store
            .load_with(
                |_, _, _| Some(Ok(rect)),
                |job, tile, merged, s| tiles.push((job, tile, merged, s)),
            )
            .unwrap();
        assert_eq!(tiles, vec![(JobId(7), 3, 2, sums.clone())]);
        assert_eq!(snap.pending, vec![(JobId(7), 3, 5, 1), (JobId(7), 3, 9, 4)]);
        let image = store.image_snapshot().unwrap();
        assert_eq!(image.tile(JobId(7), 3, rect).unwrap(), Some(sums.clone()));
        assert_eq!(image.tile(JobId(7), 4, rect).unwrap(), None);
    }
}
