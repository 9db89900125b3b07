//! The wire format (protocol version 1; `docs/bridge.md` is the reference).
//!
//! Every message is a frame: a little-endian `u32` byte length, then the payload. A request's first
//! payload byte is an [`Op`]; an answer's first byte is [`STATUS_OK`] followed by the body, or
//! [`STATUS_ERR`] followed by a UTF-8 message. Numbers on the hot path (observations, actions,
//! states) travel as little-endian `f64` arrays; control data (HELLO, RESET, RENDER,
//! PRIVILEGED, BENCH) as JSON.
use std::io::{Read, Write};

use serde::{Deserialize, Serialize};

/// Version spoken by this crate and `bridges/dillo_bridge.py`.
pub const PROTOCOL_VERSION: u32 = 1;
/// Answer status: success, body follows.
pub const STATUS_OK: u8 = 0;
/// Answer status: the environment refused, a UTF-8 message follows.
pub const STATUS_ERR: u8 = 1;
/// Largest frame either side accepts (64 MiB: a 2k x 2k RGB frame fits).
pub const MAX_FRAME: usize = 64 << 20;

/// Request opcodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    /// `{}` -> JSON [`Hello`].
    Hello = 1,
    /// JSON `{"task", "init_state"}` -> `f64[obs_dim]`.
    Reset = 2,
    /// `f64[action_dim]` -> `f64 reward, u8 flags (1 success, 2 terminated, 4 truncated), f64[obs_dim]`.
    Step = 3,
    /// `{}` -> JSON object of privileged state.
    Privileged = 4,
    /// `{}` -> `f64[..]` full state.
    Snapshot = 5,
    /// `f64[..]` -> `{}`.
    Restore = 6,
    /// JSON `{"camera", "width", "height"}` -> `u32 width, u32 height, RGB bytes`.
    Render = 7,
    /// `{}` -> `{}`, then the process exits.
    Close = 8,
    /// JSON `{"steps"}` -> JSON `{"steps", "seconds"}`: in-process stepping timed by the environment.
    Bench = 9,
    /// `{}` -> `f64[action_dim]`: the environment's scripted expert's action for the current state.
    Expert = 10,
}

impl Op {
    /// Lower-case name for messages.
    pub fn name(self) -> &'static str {
        match self {
            Op::Hello => "hello",
            Op::Reset => "reset",
            Op::Step => "step",
            Op::Privileged => "privileged",
            Op::Snapshot => "snapshot",
            Op::Restore => "restore",
            Op::Render => "render",
            Op::Close => "close",
            Op::Bench => "bench",
            Op::Expert => "expert",
        }
    }
}

/// What an environment says about itself in answer to HELLO.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Protocol version the environment speaks.
    pub protocol: u32,
    /// Environment name, e.g. `libero`.
    pub name: String,
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// Step limit of an episode.
    pub max_steps: usize,
    /// Task names it can reset into.
    pub tasks: Vec<String>,
    /// Camera names it can render.
    #[serde(default)]
    pub cameras: Vec<String>,
    /// Whether SNAPSHOT/RESTORE work.
    #[serde(default)]
    pub can_snapshot: bool,
    /// Whether RENDER works.
    #[serde(default)]
    pub can_render: bool,
    /// Whether EXPERT works (a scripted expert reading privileged state).
    #[serde(default)]
    pub has_expert: bool,
    /// Seconds per step, if the environment says.
    #[serde(default)]
    pub control_dt: Option<f64>,
}

/// Write one frame.
pub fn write_frame(w: &mut impl Write, payload: &[u8]) -> std::io::Result<()> {
    let n = u32::try_from(payload.len())
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "frame over 4 GiB"))?;
    w.write_all(&n.to_le_bytes())?;
    w.write_all(payload)?;
    w.flush()
}

/// Read one frame; `Ok(None)` at a clean end of input.
pub fn read_frame(r: &mut impl Read) -> std::io::Result<Option<Vec<u8>>> {
    let mut head = [0u8; 4];
    let mut got = 0;
    while got < 4 {
        match r.read(&mut head[got..])? {
            0 if got == 0 => return Ok(None),
            0 => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "end of input inside a frame header",
                ))
            }
            n => got += n,
        }
    }
    let n = u32::from_le_bytes(head) as usize;
    if n > MAX_FRAME {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "frame of {n} bytes is over the {MAX_FRAME}-byte limit (its header reads {:?}: \
                 is something else writing to the protocol's stdout?)",
                String::from_utf8_lossy(&head)
            ),
        ));
    }
    let mut buf = vec![0u8; n];
    r.read_exact(&mut buf)?;
    Ok(Some(buf))
}

/// A request payload: the opcode, then the body.
pub fn request(op: Op, body: &[u8]) -> Vec<u8> {
    let mut v = Vec::with_capacity(1 + body.len());
    v.push(op as u8);
    v.extend_from_slice(body);
    v
}

/// Little-endian `f64` bytes of `values`.
pub fn f64_bytes(values: impl IntoIterator<Item = f64>) -> Vec<u8> {
    values.into_iter().flat_map(f64::to_le_bytes).collect()
}

/// `f64` values of little-endian bytes; `None` if the length is not a multiple of 8.
pub fn f64s(bytes: &[u8]) -> Option<Vec<f64>> {
    if bytes.len() % 8 != 0 {
        return None;
    }
    Some(
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_reject_truncation_and_oversize() {
        let mut buf = Vec::new();
        write_frame(&mut buf, b"abc").unwrap();
        write_frame(&mut buf, b"").unwrap();
        let mut r = &buf[..];
        assert_eq!(read_frame(&mut r).unwrap().unwrap(), b"abc");
        assert_eq!(read_frame(&mut r).unwrap().unwrap(), b"");
        assert!(read_frame(&mut r).unwrap().is_none());
        let mut cut = &buf[..5];
        assert!(read_frame(&mut cut).is_err());
        let mut half_head = &buf[..2];
        assert!(read_frame(&mut half_head).is_err());
        let big = ((MAX_FRAME + 1) as u32).to_le_bytes();
        assert!(read_frame(&mut &big[..])
            .unwrap_err()
            .to_string()
            .contains("limit"));
    }

    #[test]
    fn f64_arrays_round_trip() {
        let v = [1.5, -0.0, f64::MAX, 1e-300];
        assert_eq!(f64s(&f64_bytes(v)).unwrap(), v);
        assert!(f64s(&[0u8; 7]).is_none());
        assert_eq!(request(Op::Step, &[9]), vec![3, 9]);
    }
}
