//! Sharding and local parallelism: which runs of a campaign or the catalog belong to shard
//! M of N, and a small pool that runs items on N threads.
//!
//! A run belongs to a shard by the hash of its stable id (a campaign run's index, a
//! catalog scenario's name) — like cargo-nextest's `--partition hash:M/N` — so adding runs
//! never moves the others to another shard, and every machine computes the same split
//! without talking to the others. The hash is FNV-1a 64 with the splitmix64 finaliser,
//! written out here: `std`'s hasher may change between Rust releases, and shards built with
//! two toolchains must agree.

use can_protocol::error::BadValue;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// The splitmix64 output function of state `x` (one step: add the golden gamma, mix).
/// `splitmix64(0)` is 0xE220A8397B1DCDAF, the generator's first output from state 0.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub use can_protocol::hash::fnv1a64;

/// The stable hash of a run id: FNV-1a, then splitmix64 so that ids differing only in their
/// last digit spread over all shards (FNV's low bits alone follow the last byte closely).
pub fn stable_hash(id: &str) -> u64 {
    splitmix64(fnv1a64(id.as_bytes()))
}

/// Shard M of N (M in 1..=N, as written on the command line).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// M, 1-based.
    pub index: u64,
    /// N.
    pub count: u64,
}

impl Shard {
    /// The whole set (1/1).
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// Whether the run with stable id `id` belongs to this shard.
    pub fn contains(&self, id: &str) -> bool {
        self.count <= 1 || stable_hash(id) % self.count == self.index - 1
    }

    /// The shard given on the command line, else the one of a Kubernetes Indexed Job
    /// (`JOB_COMPLETION_INDEX`, 0-based, of `JOB_COMPLETIONS`), else the whole set.
    pub fn resolve(arg: Option<Shard>) -> Result<Shard, BadValue> {
        if let Some(s) = arg {
            return Ok(s);
        }
        Shard::from_env(
            std::env::var("JOB_COMPLETION_INDEX").ok().as_deref(),
            std::env::var("JOB_COMPLETIONS").ok().as_deref(),
        )
    }

    /// The shard of an Indexed Job from its two variables' values (tests pass them in).
    pub fn from_env(index: Option<&str>, count: Option<&str>) -> Result<Shard, BadValue> {
        match (index, count) {
            (None, _) => Ok(Shard::ALL),
            (Some(i), Some(n)) => {
                let i: u64 = i.trim().parse().map_err(|_| {
                    BadValue::new("JOB_COMPLETION_INDEX", i, "not a non-negative integer")
                })?;
                let n: u64 = n
                    .trim()
                    .parse()
                    .map_err(|_| BadValue::new("JOB_COMPLETIONS", n, "not a positive integer"))?;
                if n == 0 || i >= n {
                    return Err(BadValue::new(
                        "JOB_COMPLETION_INDEX",
                        &i.to_string(),
                        format!(
                            "must be below JOB_COMPLETIONS ({n}): the Job's indexes run from 0 \
                             to spec.completions − 1"
                        ),
                    ));
                }
                format!("{}/{n}", i + 1).parse()
            }
            (Some(i), None) => Err(BadValue::new(
                "JOB_COMPLETION_INDEX",
                i,
                "set, but JOB_COMPLETIONS is not (set it to the Job's spec.completions, or give \
                 --shard M/N)",
            )),
        }
    }
}

impl std::str::FromStr for Shard {
    type Err = BadValue;
    /// `M/N` or `hash:M/N` (nextest's spelling), 1 ≤ M ≤ N.
    fn from_str(s: &str) -> Result<Shard, BadValue> {
        let bad = |why: String| BadValue::new("shard", s, why);
        let body = s.strip_prefix("hash:").unwrap_or(s);
        let (m, n) = body
            .split_once('/')
            .ok_or_else(|| bad("expected M/N, e.g. 2/4".into()))?;
        let num = |v: &str| {
            v.trim()
                .parse::<u64>()
                .map_err(|_| bad(format!("'{v}' is not a positive integer")))
        };
        let (index, count) = (num(m)?, num(n)?);
        if count == 0 || index == 0 || index > count {
            return Err(bad("need 1 ≤ M ≤ N".into()));
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The default number of local parallel runs: the cores this process may use.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Apply `f` to every item on `jobs` threads (each takes the next item when it is free) and
/// return the results in the items' order. Each call of `f` runs on one thread from start to
/// end: a run's child processes are forked by, and die with, the thread that runs it.
/// `stop` is polled before each item: once it returns true, the remaining items are skipped
/// (their results are None).
pub fn parallel<T: Sync, R: Send>(
    jobs: usize,
    items: &[T],
    stop: impl Fn() -> bool + Sync,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<Option<R>> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, items.len().max(1)) {
            s.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::SeqCst);
                if k >= items.len() || stop() {
                    break;
                }
                let r = f(&items[k]);
                if let Ok(mut v) = results.lock() {
                    v[k] = Some(r);
                }
            });
        }
    });
    results.into_inner().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_match_published_vectors() {
        // splitmix64 from state 0: first outputs of the reference generator.
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn shards_partition_and_adding_runs_moves_none() {
        let ids: Vec<String> = (0..400).map(|i| i.to_string()).collect();
        let n = 4;
        let shards: Vec<Shard> = (1..=n).map(|m| Shard { index: m, count: n }).collect();
        let mut sizes = [0usize; 4];
        for id in &ids {
            let owners: Vec<usize> = (0..4).filter(|&k| shards[k].contains(id)).collect();
            assert_eq!(owners.len(), 1, "{id}: {owners:?}");
            sizes[owners[0]] += 1;
        }
        // 400 ids over 4 shards: 100 ± 4σ (σ = √(400·¼·¾) ≈ 8.7).
        assert!(sizes.iter().all(|&s| (65..=135).contains(&s)), "{sizes:?}");
        // The owner of an id is a function of the id alone: more runs change nothing.
        let before: Vec<u64> = ids.iter().map(|id| stable_hash(id) % n).collect();
        let more: Vec<String> = (0..800).map(|i| i.to_string()).collect();
        let after: Vec<u64> = more[..400].iter().map(|id| stable_hash(id) % n).collect();
        assert_eq!(before, after);
    }

    #[test]
    fn shard_syntax_and_job_variables() {
        assert_eq!("2/4".parse::<Shard>(), Ok(Shard { index: 2, count: 4 }));
        assert_eq!(
            "hash:1/3".parse::<Shard>(),
            Ok(Shard { index: 1, count: 3 })
        );
        for bad in ["0/4", "5/4", "1/0", "x/2", "3"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        // JOB_COMPLETION_INDEX is 0-based: index 3 of 4 completions is shard 4/4.
        assert_eq!(
            Shard::from_env(Some("3"), Some("4")),
            Ok(Shard { index: 4, count: 4 })
        );
        assert_eq!(Shard::from_env(None, Some("4")), Ok(Shard::ALL));
        assert!(Shard::from_env(Some("4"), Some("4")).is_err());
        assert!(Shard::from_env(Some("1"), None).is_err());
    }

    #[test]
    fn the_pool_keeps_the_items_order() {
        let items: Vec<u64> = (0..37).collect();
        let out = parallel(3, &items, || false, |x| x * x);
        assert_eq!(out, items.iter().map(|x| Some(x * x)).collect::<Vec<_>>());
        let none = parallel(2, &items, || true, |x| *x);
        assert!(none.iter().all(Option::is_none));
    }
}
