//! The transformer: observation tokens and a task token through a pre-LayerNorm encoder into a
//! memory, learned queries through a decoder into a Gaussian mixture per chunk step. Parameters
//! are named by their builder path (`enc0.self.q.weight`, `dec1.lnc.bias`, `head.weight`).
use candle_core::{Tensor, D};
use candle_nn::{Init, Linear, Module};
use dillo_nn::{layer_norm, linear_scaled, LayerNorm, VarBuilder};

use super::config::ActNet;
use crate::error::Result;

/// Multi-head attention (`q`, `k`, `v`, `o`).
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl Attention {
    fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear_scaled(d, d, 1.0, vb.pp("q"))?,
            k: linear_scaled(d, d, 1.0, vb.pp("k"))?,
            v: linear_scaled(d, d, 1.0, vb.pp("v"))?,
            o: linear_scaled(d, d, 1.0, vb.pp("o"))?,
            heads,
        })
    }
    /// `x: [B, Tq, d]` attends to `m: [B, Tk, d]`.
    fn forward(&self, x: &Tensor, m: &Tensor) -> Result<Tensor> {
        let (b, tq, d) = x.dims3()?;
        let tk = m.dims3()?.1;
        let dh = d / self.heads;
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            Ok(t.reshape((b, n, self.heads, dh))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split(self.q.forward(x)?, tq)?;
        let k = split(self.k.forward(m)?, tk)?;
        let v = split(self.v.forward(m)?, tk)?;
        let att = (q.matmul(&k.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let y = att
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, tq, d))?;
        Ok(self.o.forward(&y)?)
    }
}

/// A pre-LayerNorm transformer block: self-attention (`self`, after `ln1`), in the decoder
/// cross-attention to the memory (`cross`, after `lnc`), and a GELU feed-forward (`ff1`, `ff2`,
/// after `ln2`), each with a residual connection.
struct Block {
    ln1: LayerNorm,
    self_att: Attention,
    cross: Option<(LayerNorm, Attention)>,
    ln2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
}

impl Block {
    fn new(net: &ActNet, cross: bool, vb: VarBuilder) -> Result<Self> {
        let d = net.embed;
        Ok(Self {
            ln1: layer_norm(d, vb.pp("ln1"))?,
            self_att: Attention::new(d, net.heads, vb.pp("self"))?,
            cross: if cross {
                Some((
                    layer_norm(d, vb.pp("lnc"))?,
                    Attention::new(d, net.heads, vb.pp("cross"))?,
                ))
            } else {
                None
            },
            ln2: layer_norm(d, vb.pp("ln2"))?,
            ff1: linear_scaled(d, net.ff, 1.0, vb.pp("ff1"))?,
            ff2: linear_scaled(net.ff, d, 1.0, vb.pp("ff2"))?,
        })
    }
    fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let h = self.ln1.forward(x)?;
        let mut x = (x + self.self_att.forward(&h, &h)?)?;
        if let (Some((ln, att)), Some(m)) = (&self.cross, memory) {
            x = (&x + att.forward(&ln.forward(&x)?, m)?)?;
        }
        let h = self.ff1.forward(&self.ln2.forward(&x)?)?.gelu()?;
        Ok((&x + self.ff2.forward(&h)?)?)
    }
}

/// Mixture parameters for a batch: logits `[B, T, M]`, means and log-stds `[B, T, M, A]`.
pub(super) struct Mixture {
    pub(super) logits: Tensor,
    pub(super) mean: Tensor,
    pub(super) log_std: Tensor,
}

/// The whole network: token projections `tok{i}`, the task embedding `task_emb`, position
/// embeddings `pos`, encoder blocks `enc{i}` and `enc_ln`, decoder queries `queries`, decoder
/// blocks `dec{i}` and `dec_ln`, and the mixture head `head`.
pub(super) struct ActModel {
    tok: Vec<Linear>,
    task_emb: Tensor,
    pos: Tensor,
    enc: Vec<Block>,
    enc_ln: LayerNorm,
    queries: Tensor,
    dec: Vec<Block>,
    dec_ln: LayerNorm,
    head: Linear,
}

/// Embeddings start small (std 0.02).
const EMBEDDING_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

impl ActModel {
    pub(super) fn new(net: &ActNet, vb: VarBuilder) -> Result<Self> {
        let d = net.embed;
        let tok = net
            .token_ranges()
            .iter()
            .enumerate()
            .map(|(i, (a, b))| Ok(linear_scaled(b - a, d, 1.0, vb.pp(format!("tok{i}")))?))
            .collect::<Result<Vec<_>>>()?;
        let task_emb = vb.get_with_hints((net.tasks.len(), d), "task_emb", EMBEDDING_INIT)?;
        let n_tok = net.token_ranges().len() + 1;
        let pos = vb.get_with_hints((1, n_tok, d), "pos", EMBEDDING_INIT)?;
        let enc = (0..net.enc_layers)
            .map(|i| Block::new(net, false, vb.pp(format!("enc{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let enc_ln = layer_norm(d, vb.pp("enc_ln"))?;
        let queries = vb.get_with_hints((1, net.chunk, d), "queries", EMBEDDING_INIT)?;
        let dec = (0..net.dec_layers)
            .map(|i| Block::new(net, true, vb.pp(format!("dec{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let dec_ln = layer_norm(d, vb.pp("dec_ln"))?;
        // The head starts at half the usual scale.
        let head_out = net.modes * (1 + 2 * net.action_dim);
        let head = linear_scaled(d, head_out, 0.5, vb.pp("head"))?;
        Ok(Self {
            tok,
            task_emb,
            pos,
            enc,
            enc_ln,
            queries,
            dec,
            dec_ln,
            head,
        })
    }

    /// Encoder memory `[B, tokens + 1, d]` for features `[B, feature_dim]` and task indices `[B]`
    /// (u32).
    pub(super) fn encode(&self, obs: &Tensor, task_idx: &Tensor, net: &ActNet) -> Result<Tensor> {
        let mut toks = vec![self.task_emb.index_select(task_idx, 0)?.unsqueeze(1)?];
        for (i, (a, b)) in net.token_ranges().iter().enumerate() {
            toks.push(
                self.tok[i]
                    .forward(&obs.narrow(1, *a, b - a)?)?
                    .unsqueeze(1)?,
            );
        }
        let mut x = Tensor::cat(&toks, 1)?.broadcast_add(&self.pos)?;
        for blk in &self.enc {
            x = blk.forward(&x, None)?;
        }
        Ok(self.enc_ln.forward(&x)?)
    }

    pub(super) fn decode(&self, memory: &Tensor, net: &ActNet) -> Result<Mixture> {
        let b = memory.dims3()?.0;
        let mut x = self
            .queries
            .broadcast_as((b, net.chunk, net.embed))?
            .contiguous()?;
        for blk in &self.dec {
            x = blk.forward(&x, Some(memory))?;
        }
        let h = self.head.forward(&self.dec_ln.forward(&x)?)?; // [B, T, M*(1+2A)]
        let (m, a) = (net.modes, net.action_dim);
        let logits = h.narrow(2, 0, m)?;
        let mean = h.narrow(2, m, m * a)?.reshape((b, net.chunk, m, a))?;
        let log_std = h
            .narrow(2, m + m * a, m * a)?
            .reshape((b, net.chunk, m, a))?
            .clamp(-7.0f32, 2.0f32)?;
        Ok(Mixture {
            logits,
            mean,
            log_std,
        })
    }
}
