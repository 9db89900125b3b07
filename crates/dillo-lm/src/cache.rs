//! Key/value caches.
//!
//! [`KvCache`] holds, per layer, keys and values of shape (b, kv_heads, s, head_dim). Tensors are never
//! modified in place (appending builds new tensors), so cloning a cache is cheap and a clone can be extended
//! independently: a [`PromptCache`] computed once can serve any number of later calls.

use candle_core::Tensor;

use crate::error::Result;

/// Per-layer key/value cache for a batch of b sequences sharing the same positions.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    pub(crate) layers: Vec<Option<(Tensor, Tensor)>>,
    len: usize,
    batch: usize,
}

impl KvCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }
    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Batch size (0 while empty).
    pub fn batch(&self) -> usize {
        self.batch
    }
    pub(crate) fn ensure_layers(&mut self, n: usize) {
        if self.layers.len() < n {
            self.layers.resize(n, None);
        }
    }
    pub(crate) fn set_len(&mut self, len: usize, batch: usize) {
        self.len = len;
        self.batch = batch;
    }

    /// Keeps only the sequences at `rows` (e.g. the unfinished ones during decoding).
    pub fn select(&self, rows: &[u32]) -> Result<KvCache> {
        if rows.is_empty() || self.layers.is_empty() {
            return Ok(KvCache::new());
        }
        let dev = self
            .layers
            .iter()
            .flatten()
            .next()
            .map(|(k, _)| k.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let idx = Tensor::new(rows, &dev)?;
        let layers = self
            .layers
            .iter()
            .map(|l| match l {
                Some((k, v)) => Ok(Some((k.index_select(&idx, 0)?, v.index_select(&idx, 0)?))),
                None => Ok(None),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(KvCache {
            layers,
            len: self.len,
            batch: rows.len(),
        })
    }

    /// Detaches all cached tensors from the autograd graph.
    pub fn detach(&self) -> KvCache {
        KvCache {
            layers: self
                .layers
                .iter()
                .map(|l| l.as_ref().map(|(k, v)| (k.detach(), v.detach())))
                .collect(),
            len: self.len,
            batch: self.batch,
        }
    }
}

/// The cache of a shared prompt (batch 1), computed once by `Backbone::prompt_cache` and reused across a
/// batch of candidates and across calls.
#[derive(Debug, Clone)]
pub struct PromptCache {
    cache: KvCache,
}

impl PromptCache {
    /// Wraps a batch-1 cache.
    pub fn new(cache: KvCache) -> Self {
        PromptCache { cache }
    }
    /// Number of prompt positions.
    pub fn len(&self) -> usize {
        self.cache.len()
    }
    /// Whether the prompt is empty.
    pub fn is_empty(&self) -> bool {
        self.cache.is_empty()
    }
    /// The underlying batch-1 cache.
    pub fn as_cache(&self) -> &KvCache {
        &self.cache
    }
    /// A cache for `n` sequences that all start with this prompt (keys/values repeated along the batch).
    pub fn expand(&self, n: usize) -> Result<KvCache> {
        if n == 1 || self.cache.is_empty() {
            let mut c = self.cache.clone();
            if c.is_empty() {
                c.batch = 0;
            }
            return Ok(c);
        }
        let layers = self
            .cache
            .layers
            .iter()
            .map(|l| match l {
                Some((k, v)) => Ok(Some((k.repeat((n, 1, 1, 1))?, v.repeat((n, 1, 1, 1))?))),
                None => Ok(None),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(KvCache {
            layers,
            len: self.cache.len,
            batch: n,
        })
    }
}
