//! SentencePiece-style BPE tokenizer (Gemma), built from GGUF metadata or from a Hugging Face `tokenizer.json`.
//!
//! Encoding: control and user-defined tokens (`<start_of_turn>`, `"\n"`, runs of spaces, `<table>`, ...) are
//! matched first on the raw text (longest match); the text between them has its spaces replaced by U+2581
//! (no prefix space for Gemma-3) and is split by BPE: starting from characters, the adjacent pair with the best
//! merge priority is merged repeatedly (leftmost first on ties). For a GGUF vocabulary the priority is the
//! score of the merged piece (the merges are derived from the scores); for `tokenizer.json` it is the rank of
//! the merge in its list. Characters left without a piece fall back to `<0xXX>` byte tokens.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

use crate::error::{LmError, Result};

/// The word-piece space marker U+2581.
pub const SPACE: char = '\u{2581}';

/// Kind of a vocabulary entry (the GGUF `token_type` values 1..6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenKind {
    /// An ordinary piece that BPE may produce.
    Normal,
    /// The unknown token.
    Unknown,
    /// A control token (`<bos>`, `<start_of_turn>`, ...): special, matched on raw text, skipped when decoding
    /// with `skip_special`.
    Control,
    /// A user-defined piece matched on raw text (`"\n"`, runs of spaces, HTML tags).
    UserDefined,
    /// An unused slot.
    Unused,
    /// A byte-fallback piece `<0xXX>`.
    Byte,
}

impl TokenKind {
    /// Maps a GGUF `token_type` value.
    pub fn from_gguf(t: i32) -> Self {
        match t {
            2 => TokenKind::Unknown,
            3 => TokenKind::Control,
            4 => TokenKind::UserDefined,
            5 => TokenKind::Unused,
            6 => TokenKind::Byte,
            _ => TokenKind::Normal,
        }
    }
}

#[derive(Debug, Clone)]
enum MergeRule {
    /// Priority = score of the merged piece (GGUF / SentencePiece).
    Scores,
    /// Priority = -rank of the pair (tokenizer.json merges list).
    Ranks(HashMap<(u32, u32), u32>),
}

/// A Gemma tokenizer. Cheap to share behind an `Arc`; `encode`/`decode` take `&self`.
#[derive(Debug, Clone)]
pub struct Tokenizer {
    pieces: Vec<String>,
    kinds: Vec<TokenKind>,
    scores: Vec<f32>,
    piece_to_id: HashMap<String, u32>,
    rule: MergeRule,
    byte_ids: Vec<Option<u32>>,
    /// Raw-text matched tokens, grouped by first byte, longest first.
    added_by_first: HashMap<u8, Vec<(String, u32)>>,
    bos: u32,
    eos: u32,
    unk: u32,
    pad: u32,
    add_bos: bool,
    prefix_space: bool,
}

/// Special-token ids and flags of a tokenizer.
#[derive(Debug, Clone, Copy)]
pub struct SpecialIds {
    /// Beginning of sequence (Gemma: 2).
    pub bos: u32,
    /// End of sequence (Gemma: 1).
    pub eos: u32,
    /// Unknown (Gemma: 3).
    pub unk: u32,
    /// Padding (Gemma: 0).
    pub pad: u32,
}

#[derive(PartialEq)]
struct Cand {
    prio: f64,
    left_start: usize,
    left: usize,
    right: usize,
    left_len: usize,
    right_len: usize,
    id: u32,
}
impl Eq for Cand {}
impl PartialOrd for Cand {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Cand {
    fn cmp(&self, other: &Self) -> Ordering {
        self.prio
            .total_cmp(&other.prio)
            .then_with(|| other.left_start.cmp(&self.left_start))
    }
}

#[derive(Clone, Copy)]
struct Sym {
    start: usize,
    end: usize,
    id: Option<u32>,
    prev: Option<usize>,
    next: Option<usize>,
    alive: bool,
}

impl Tokenizer {
    /// Builds a score-based (SentencePiece BPE) tokenizer from a vocabulary, as stored in GGUF metadata.
    pub fn from_pieces(
        pieces: Vec<String>,
        scores: Vec<f32>,
        kinds: Vec<TokenKind>,
        special: SpecialIds,
        add_bos: bool,
        prefix_space: bool,
    ) -> Result<Self> {
        if pieces.len() != scores.len() || pieces.len() != kinds.len() {
            return Err(LmError::Format(format!(
                "tokenizer: {} pieces, {} scores, {} types",
                pieces.len(),
                scores.len(),
                kinds.len()
            )));
        }
        Self::build(
            pieces,
            scores,
            kinds,
            MergeRule::Scores,
            special,
            add_bos,
            prefix_space,
        )
    }

    fn build(
        pieces: Vec<String>,
        scores: Vec<f32>,
        kinds: Vec<TokenKind>,
        rule: MergeRule,
        special: SpecialIds,
        add_bos: bool,
        prefix_space: bool,
    ) -> Result<Self> {
        let mut piece_to_id = HashMap::with_capacity(pieces.len());
        let mut byte_ids = vec![None; 256];
        for (i, p) in pieces.iter().enumerate() {
            piece_to_id.entry(p.clone()).or_insert(i as u32);
            if kinds[i] == TokenKind::Byte {
                if let Some(b) = parse_byte_piece(p) {
                    byte_ids[b as usize] = Some(i as u32);
                }
            }
        }
        let mut t = Tokenizer {
            pieces,
            kinds,
            scores,
            piece_to_id,
            rule,
            byte_ids,
            added_by_first: HashMap::new(),
            bos: special.bos,
            eos: special.eos,
            unk: special.unk,
            pad: special.pad,
            add_bos,
            prefix_space,
        };
        t.rebuild_added();
        Ok(t)
    }

    fn rebuild_added(&mut self) {
        let mut m: HashMap<u8, Vec<(String, u32)>> = HashMap::new();
        for (i, p) in self.pieces.iter().enumerate() {
            if matches!(self.kinds[i], TokenKind::Control | TokenKind::UserDefined) && !p.is_empty()
            {
                m.entry(p.as_bytes()[0])
                    .or_default()
                    .push((p.clone(), i as u32));
            }
        }
        for v in m.values_mut() {
            v.sort_by(|a, b| b.0.len().cmp(&a.0.len()).then(a.1.cmp(&b.1)));
        }
        self.added_by_first = m;
    }

    /// Loads a Hugging Face `tokenizer.json` (BPE model with merges, byte fallback, added tokens).
    pub fn from_tokenizer_json(path: &std::path::Path) -> Result<Self> {
        let s = std::fs::read_to_string(path).map_err(|e| LmError::io(path, e))?;
        Self::from_tokenizer_json_str(&s)
    }

    /// Parses the contents of a Hugging Face `tokenizer.json`.
    pub fn from_tokenizer_json_str(s: &str) -> Result<Self> {
        let v: serde_json::Value =
            serde_json::from_str(s).map_err(|e| LmError::Format(format!("tokenizer.json: {e}")))?;
        let bad = |m: &str| LmError::Format(format!("tokenizer.json: {m}"));
        let model = v.get("model").ok_or_else(|| bad("no model"))?;
        if model.get("type").and_then(|t| t.as_str()).unwrap_or("BPE") != "BPE" {
            return Err(bad("only BPE models are supported"));
        }
        let vocab = model
            .get("vocab")
            .and_then(|x| x.as_object())
            .ok_or_else(|| bad("no vocab"))?;
        let mut n = vocab.len();
        let added = v
            .get("added_tokens")
            .and_then(|x| x.as_array())
            .cloned()
            .unwrap_or_default();
        for a in &added {
            if let Some(id) = a.get("id").and_then(|x| x.as_u64()) {
                n = n.max(id as usize + 1);
            }
        }
        for id in vocab.values().filter_map(|x| x.as_u64()) {
            n = n.max(id as usize + 1);
        }
        let mut pieces = vec![String::new(); n];
        let mut kinds = vec![TokenKind::Unused; n];
        for (p, id) in vocab {
            let id = id.as_u64().ok_or_else(|| bad("vocab id"))? as usize;
            pieces[id] = p.clone();
            kinds[id] = if parse_byte_piece(p).is_some() {
                TokenKind::Byte
            } else {
                TokenKind::Normal
            };
        }
        for a in &added {
            let id = a
                .get("id")
                .and_then(|x| x.as_u64())
                .ok_or_else(|| bad("added id"))? as usize;
            let content = a
                .get("content")
                .and_then(|x| x.as_str())
                .ok_or_else(|| bad("added content"))?;
            let special = a.get("special").and_then(|x| x.as_bool()).unwrap_or(false);
            pieces[id] = content.to_string();
            kinds[id] = if special {
                TokenKind::Control
            } else {
                TokenKind::UserDefined
            };
        }
        let unk_piece = model.get("unk_token").and_then(|x| x.as_str());
        let mut ranks = HashMap::new();
        let lookup: HashMap<&str, u32> = pieces
            .iter()
            .enumerate()
            .map(|(i, p)| (p.as_str(), i as u32))
            .collect();
        if let Some(merges) = model.get("merges").and_then(|x| x.as_array()) {
            for (rank, m) in merges.iter().enumerate() {
                let (a, b) = match m {
                    serde_json::Value::String(s) => {
                        let mut it = s.splitn(2, ' ');
                        (
                            it.next().unwrap_or("").to_string(),
                            it.next().unwrap_or("").to_string(),
                        )
                    }
                    serde_json::Value::Array(x) if x.len() == 2 => (
                        x[0].as_str().unwrap_or("").to_string(),
                        x[1].as_str().unwrap_or("").to_string(),
                    ),
                    _ => return Err(bad("merge entry")),
                };
                if let (Some(&ia), Some(&ib)) = (lookup.get(a.as_str()), lookup.get(b.as_str())) {
                    ranks.entry((ia, ib)).or_insert(rank as u32);
                }
            }
        }
        let find = |name: &str, dflt: u32| lookup.get(name).copied().unwrap_or(dflt);
        let special = SpecialIds {
            bos: find("<bos>", 2),
            eos: find("<eos>", 1),
            unk: unk_piece
                .map(|u| find(u, 3))
                .unwrap_or_else(|| find("<unk>", 3)),
            pad: find("<pad>", 0),
        };
        if (special.unk as usize) < n {
            kinds[special.unk as usize] = TokenKind::Unknown;
        }
        let norm = v
            .get("normalizer")
            .map(|x| x.to_string())
            .unwrap_or_default();
        let prefix_space = norm.contains("Prepend");
        let post = v
            .get("post_processor")
            .map(|x| x.to_string())
            .unwrap_or_default();
        let add_bos = post.is_empty() || post == "null" || post.contains("<bos>");
        let scores = vec![0.0; n];
        Self::build(
            pieces,
            scores,
            kinds,
            MergeRule::Ranks(ranks),
            special,
            add_bos,
            prefix_space,
        )
    }

    /// Writes this tokenizer as a Hugging Face `tokenizer.json` (merges derived from the scores for a
    /// score-based vocabulary). Loading the result with [`Tokenizer::from_tokenizer_json`] gives the same ids.
    pub fn to_tokenizer_json(&self) -> serde_json::Value {
        use serde_json::json;
        let mut vocab = serde_json::Map::new();
        let mut added = Vec::new();
        for (i, p) in self.pieces.iter().enumerate() {
            match self.kinds[i] {
                TokenKind::Control | TokenKind::UserDefined => added.push(json!({
                    "id": i, "content": p, "single_word": false, "lstrip": false, "rstrip": false,
                    "normalized": false, "special": self.kinds[i] == TokenKind::Control
                })),
                _ => {}
            }
            vocab.insert(p.clone(), json!(i));
        }
        let merges: Vec<serde_json::Value> = self
            .merge_list()
            .into_iter()
            .map(|(a, b)| json!([self.pieces[a as usize], self.pieces[b as usize]]))
            .collect();
        let normalizer = if self.prefix_space {
            json!({"type": "Sequence", "normalizers": [
                {"type": "Prepend", "prepend": SPACE.to_string()},
                {"type": "Replace", "pattern": {"String": " "}, "content": SPACE.to_string()}]})
        } else {
            json!({"type": "Replace", "pattern": {"String": " "}, "content": SPACE.to_string()})
        };
        json!({
            "version": "1.0",
            "added_tokens": added,
            "normalizer": normalizer,
            "pre_tokenizer": null,
            "post_processor": if self.add_bos { json!({"type": "TemplateProcessing",
                "single": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}]}) } else { json!(null) },
            "decoder": {"type": "Sequence", "decoders": [
                {"type": "Replace", "pattern": {"String": SPACE.to_string()}, "content": " "},
                {"type": "ByteFallback"}, {"type": "Fuse"}]},
            "model": {"type": "BPE", "dropout": null, "unk_token": self.pieces.get(self.unk as usize),
                "continuing_subword_prefix": null, "end_of_word_suffix": null, "fuse_unk": true,
                "byte_fallback": true, "ignore_merges": false, "vocab": vocab, "merges": merges}
        })
    }

    /// The merge list in priority order. For a score vocabulary: every normal piece `p = a + b` with `a` and
    /// `b` in the vocabulary, ordered by the score of `p` (then by id).
    pub fn merge_list(&self) -> Vec<(u32, u32)> {
        match &self.rule {
            MergeRule::Ranks(r) => {
                let mut v: Vec<_> = r.iter().map(|(k, &rank)| (rank, *k)).collect();
                v.sort();
                v.into_iter().map(|(_, k)| k).collect()
            }
            MergeRule::Scores => {
                let mut out: Vec<(f32, u32, u32, u32)> = Vec::new();
                for (i, p) in self.pieces.iter().enumerate() {
                    if self.kinds[i] != TokenKind::Normal {
                        continue;
                    }
                    for (k, _) in p.char_indices().skip(1) {
                        let (a, b) = p.split_at(k);
                        if let (Some(&ia), Some(&ib)) =
                            (self.piece_to_id.get(a), self.piece_to_id.get(b))
                        {
                            out.push((self.scores[i], i as u32, ia, ib));
                        }
                    }
                }
                out.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
                out.into_iter().map(|(_, _, a, b)| (a, b)).collect()
            }
        }
    }

    /// Vocabulary size, including added tokens.
    pub fn vocab_size(&self) -> usize {
        self.pieces.len()
    }
    /// BOS id.
    pub fn bos_id(&self) -> u32 {
        self.bos
    }
    /// EOS id.
    pub fn eos_id(&self) -> u32 {
        self.eos
    }
    /// Padding id.
    pub fn pad_id(&self) -> u32 {
        self.pad
    }
    /// Unknown-token id.
    pub fn unk_id(&self) -> u32 {
        self.unk
    }
    /// Whether `encode_with_bos` should prepend BOS by default (GGUF `add_bos_token`).
    pub fn adds_bos(&self) -> bool {
        self.add_bos
    }
    /// Id of an exact piece (e.g. `"<end_of_turn>"`).
    pub fn token_id(&self, piece: &str) -> Option<u32> {
        self.piece_to_id.get(piece).copied()
    }
    /// The piece of an id.
    pub fn piece(&self, id: u32) -> Option<&str> {
        self.pieces.get(id as usize).map(|s| s.as_str())
    }
    /// The kind of an id.
    pub fn kind(&self, id: u32) -> Option<TokenKind> {
        self.kinds.get(id as usize).copied()
    }

    /// Appends control (special) tokens to the vocabulary; returns their ids (existing pieces keep their
    /// id). The model's embedding must grow accordingly (see `Backbone::add_special_tokens`).
    pub fn add_special_tokens(&mut self, tokens: &[&str]) -> Vec<u32> {
        let mut ids = Vec::new();
        for t in tokens {
            if let Some(&id) = self.piece_to_id.get(*t) {
                ids.push(id);
                continue;
            }
            let id = self.pieces.len() as u32;
            self.pieces.push(t.to_string());
            self.kinds.push(TokenKind::Control);
            self.scores.push(0.0);
            self.piece_to_id.insert(t.to_string(), id);
            ids.push(id);
        }
        self.rebuild_added();
        ids
    }

    /// Encodes text; control tokens written in the text (`<start_of_turn>`) are recognised. Adds BOS when
    /// `add_bos` is true.
    pub fn encode(&self, text: &str, add_bos: bool) -> Vec<u32> {
        let mut out = Vec::new();
        if add_bos {
            out.push(self.bos);
        }
        let bytes = text.as_bytes();
        let mut seg_start = 0;
        let mut i = 0;
        let mut first_segment = true;
        while i < bytes.len() {
            let mut matched = None;
            if let Some(cands) = self.added_by_first.get(&bytes[i]) {
                for (p, id) in cands {
                    if bytes[i..].starts_with(p.as_bytes()) {
                        matched = Some((p.len(), *id));
                        break;
                    }
                }
            }
            if let Some((len, id)) = matched {
                if seg_start < i {
                    self.bpe_segment(&text[seg_start..i], first_segment, &mut out);
                }
                first_segment = false;
                out.push(id);
                i += len;
                seg_start = i;
            } else {
                i += utf8_len(bytes[i]);
            }
        }
        if seg_start < bytes.len() {
            self.bpe_segment(&text[seg_start..], first_segment, &mut out);
        }
        out
    }

    fn bpe_segment(&self, raw: &str, first: bool, out: &mut Vec<u32>) {
        let mut s = String::with_capacity(raw.len() + 3);
        if self.prefix_space && first {
            s.push(SPACE);
        }
        for c in raw.chars() {
            s.push(if c == ' ' { SPACE } else { c });
        }
        let mut syms: Vec<Sym> = Vec::new();
        for (k, c) in s.char_indices() {
            let end = k + c.len_utf8();
            let n = syms.len();
            syms.push(Sym {
                start: k,
                end,
                id: self.piece_to_id.get(&s[k..end]).copied(),
                prev: if n == 0 { None } else { Some(n - 1) },
                next: None,
                alive: true,
            });
            if n > 0 {
                syms[n - 1].next = Some(n);
            }
        }
        let mut heap = BinaryHeap::new();
        for l in 0..syms.len().saturating_sub(1) {
            if let Some(c) = self.candidate(&s, &syms, l, l + 1) {
                heap.push(c);
            }
        }
        while let Some(c) = heap.pop() {
            let (l, r) = (c.left, c.right);
            if !syms[l].alive
                || !syms[r].alive
                || syms[l].next != Some(r)
                || syms[l].end - syms[l].start != c.left_len
                || syms[r].end - syms[r].start != c.right_len
            {
                continue;
            }
            syms[l].end = syms[r].end;
            syms[l].id = Some(c.id);
            syms[l].next = syms[r].next;
            syms[r].alive = false;
            if let Some(n) = syms[l].next {
                syms[n].prev = Some(l);
                if let Some(c) = self.candidate(&s, &syms, l, n) {
                    heap.push(c);
                }
            }
            if let Some(p) = syms[l].prev {
                if let Some(c) = self.candidate(&s, &syms, p, l) {
                    heap.push(c);
                }
            }
        }
        let mut cur = if syms.is_empty() { None } else { Some(0) };
        while let Some(k) = cur {
            let sy = syms[k];
            match sy.id {
                Some(id) => out.push(id),
                None => {
                    for b in s[sy.start..sy.end].bytes() {
                        out.push(self.byte_ids[b as usize].unwrap_or(self.unk));
                    }
                }
            }
            cur = sy.next;
        }
    }

    fn candidate(&self, s: &str, syms: &[Sym], l: usize, r: usize) -> Option<Cand> {
        let merged = &s[syms[l].start..syms[r].end];
        let id = *self.piece_to_id.get(merged)?;
        let prio = match &self.rule {
            MergeRule::Scores => {
                if self.kinds[id as usize] != TokenKind::Normal {
                    return None;
                }
                self.scores[id as usize] as f64
            }
            MergeRule::Ranks(r2) => {
                let key = (syms[l].id?, syms[r].id?);
                -(*r2.get(&key)? as f64)
            }
        };
        Some(Cand {
            prio,
            left_start: syms[l].start,
            left: l,
            right: r,
            left_len: syms[l].end - syms[l].start,
            right_len: syms[r].end - syms[r].start,
            id,
        })
    }

    /// Decodes ids to text (byte-fallback pieces are fused, U+2581 becomes a space). Control tokens are
    /// dropped when `skip_special` is true.
    pub fn decode(&self, ids: &[u32], skip_special: bool) -> String {
        let mut bytes = Vec::new();
        for &id in ids {
            let Some(p) = self.pieces.get(id as usize) else {
                continue;
            };
            match self.kinds[id as usize] {
                TokenKind::Byte => {
                    if let Some(b) = parse_byte_piece(p) {
                        bytes.push(b);
                    }
                }
                TokenKind::Control | TokenKind::Unused | TokenKind::Unknown if skip_special => {}
                _ => {
                    for c in p.chars() {
                        if c == SPACE {
                            bytes.push(b' ');
                        } else {
                            let mut buf = [0u8; 4];
                            bytes.extend_from_slice(c.encode_utf8(&mut buf).as_bytes());
                        }
                    }
                }
            }
        }
        let s = String::from_utf8_lossy(&bytes).into_owned();
        if self.prefix_space {
            s.strip_prefix(' ').map(|x| x.to_string()).unwrap_or(s)
        } else {
            s
        }
    }
}

fn utf8_len(b: u8) -> usize {
    match b {
        0..=0x7f => 1,
        0xc0..=0xdf => 2,
        0xe0..=0xef => 3,
        0xf0..=0xf7 => 4,
        _ => 1,
    }
}

fn parse_byte_piece(p: &str) -> Option<u8> {
    let h = p.strip_prefix("<0x")?.strip_suffix('>')?;
    if h.len() != 2 {
        return None;
    }
    u8::from_str_radix(h, 16).ok()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small Gemma-like vocabulary: control tokens, "\n", bytes, a few merges.
    pub fn toy() -> Tokenizer {
        let mut pieces: Vec<String> = [
            "<pad>",
            "<eos>",
            "<bos>",
            "<unk>",
            "<start_of_turn>",
            "\n",
            "  ",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let mut kinds = vec![
            TokenKind::Control,
            TokenKind::Control,
            TokenKind::Control,
            TokenKind::Unknown,
            TokenKind::Control,
            TokenKind::UserDefined,
            TokenKind::UserDefined,
        ];
        for b in 0..=255u8 {
            pieces.push(format!("<0x{b:02X}>"));
            kinds.push(TokenKind::Byte);
        }
        let normal = [
            "▁t", "he", "▁the", "▁c", "at", "▁cat", "▁", "t", "h", "e", "c", "a", "s", "▁s", "at▁",
        ];
        let mut scores = vec![-1000.0; pieces.len()];
        for (k, p) in normal.iter().enumerate() {
            pieces.push(p.to_string());
            kinds.push(TokenKind::Normal);
            scores.push(-(k as f32));
        }
        Tokenizer::from_pieces(
            pieces,
            scores,
            kinds,
            SpecialIds {
                bos: 2,
                eos: 1,
                unk: 3,
                pad: 0,
            },
            true,
            false,
        )
        .unwrap()
    }

    fn pieces_of(t: &Tokenizer, ids: &[u32]) -> Vec<String> {
        ids.iter()
            .map(|&i| t.piece(i).unwrap().to_string())
            .collect()
    }

    #[test]
    fn bpe_by_score_and_specials() {
        let t = toy();
        let ids = t.encode("the cat<start_of_turn>\n", false);
        assert_eq!(
            pieces_of(&t, &ids),
            vec!["t", "he", "▁cat", "<start_of_turn>", "\n"]
        );
        let ids = t.encode(" the  cats", true);
        assert_eq!(ids[0], 2);
        assert_eq!(pieces_of(&t, &ids[1..]), vec!["▁the", "  ", "c", "at", "s"]);
    }

    #[test]
    fn byte_fallback_and_roundtrip() {
        let t = toy();
        let text = "the é cat\n\nok";
        let ids = t.encode(text, false);
        assert!(ids.iter().any(|&i| t.kind(i) == Some(TokenKind::Byte)));
        assert_eq!(t.decode(&ids, true), text);
    }

    #[test]
    fn json_roundtrip_gives_same_ids() {
        let t = toy();
        let j = t.to_tokenizer_json().to_string();
        let t2 = Tokenizer::from_tokenizer_json_str(&j).unwrap();
        for text in [
            "the cat sat",
            " the  cats\n<start_of_turn>x",
            "hat at the cat",
        ] {
            assert_eq!(t.encode(text, true), t2.encode(text, true), "{text}");
        }
        assert_eq!(t2.bos_id(), 2);
        assert_eq!(t2.eos_id(), 1);
    }

    #[test]
    fn added_special_tokens_are_matched() {
        let mut t = toy();
        let ids = t.add_special_tokens(&["<success>", "<failure>"]);
        assert_eq!(
            ids,
            vec![t.vocab_size() as u32 - 2, t.vocab_size() as u32 - 1]
        );
        let enc = t.encode("<success> the cat", false);
        assert_eq!(enc[0], ids[0]);
        assert_eq!(t.decode(&enc, true), " the cat");
        assert_eq!(t.decode(&enc, false), "<success> the cat");
    }
}
