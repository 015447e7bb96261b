//! A check of a USDC (crate) layer's nested values before `openusd` reads
//! them. Its reader decodes a dictionary value by recursing into each
//! nested dictionary (and time samples into their values), one stack
//! frame group per level, following offsets the file chooses: a chain of
//! dictionaries nests as deep as the file likes, a dictionary whose entry
//! points back at itself nests forever, and one whose entries point twice
//! at the next level expands 2^depth values. This walks the same offsets
//! in a loop with an explicit stack, each value once, and bounds the
//! nesting depth and the values a field expands to.
//!
//! The layout followed is `openusd` 0.6's `CrateFile::value`: a dictionary
//! at its payload is a `u64` count, then per entry a `u32` key index and an
//! `i64` offset (relative to the offset's own position) to the entry's
//! `ValueRep`, the next entry following that `ValueRep`; time samples are
//! an offset to the times' `ValueRep`, then (after it) an offset to a
//! `u64` count followed by that many `ValueRep`s.

use std::collections::HashMap;
use std::io::Cursor;

/// Why a layer was refused.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Refusal {
    /// Values nest deeper than the limit (or forever, through a cycle).
    Deep,
    /// One field's value expands to more values than the limit.
    Many(u64),
    /// The crate's structure is unreadable; the parser would say why.
    Unreadable(String),
}

const ARRAY_BIT: u64 = 1 << 63;
const INLINED_BIT: u64 = 1 << 62;
const PAYLOAD_MASK: u64 = (1 << 48) - 1;
/// `openusd::usdc` `Type::Dictionary` and `Type::TimeSamples`.
const DICTIONARY: u64 = 31;
const TIME_SAMPLES: u64 = 46;

/// The payload of a value rep the reader recurses into, if it is one.
fn nested(rep: u64) -> Option<u64> {
    let ty = (rep >> 48) & 0xFF;
    let recursive = (ty == DICTIONARY && rep & INLINED_BIT == 0 && rep & ARRAY_BIT == 0)
        || (ty == TIME_SAMPLES && rep & INLINED_BIT == 0);
    recursive.then_some(rep & PAYLOAD_MASK)
}

fn u64_at(bytes: &[u8], at: i128) -> Option<u64> {
    let at = usize::try_from(at).ok()?;
    Some(u64::from_le_bytes(
        bytes.get(at..at.checked_add(8)?)?.try_into().ok()?,
    ))
}

/// The payloads of the values nested directly in the value at `payload`
/// of type dictionary or time samples; unreadable parts are skipped (the
/// parser reports them).
fn children(bytes: &[u8], rep: u64) -> Vec<u64> {
    let payload = i128::from(rep & PAYLOAD_MASK);
    let ty = (rep >> 48) & 0xFF;
    let mut out = Vec::new();
    // Entries take at least 12 bytes of the file each; a larger count can
    // only be offsets revisiting the same bytes.
    let most = (bytes.len() / 12) as u64;
    if ty == DICTIONARY {
        let Some(count) = u64_at(bytes, payload) else {
            return out;
        };
        let mut at = payload + 8;
        for _ in 0..count.min(most) {
            at += 4; // the key's string index
            let Some(offset) = u64_at(bytes, at) else {
                break;
            };
            let rep_at = at + i128::from(offset as i64);
            let Some(value) = u64_at(bytes, rep_at) else {
                break;
            };
            out.push(value);
            at = rep_at + 8;
        }
    } else {
        let Some(offset) = u64_at(bytes, payload) else {
            return out;
        };
        let after_times = payload + i128::from(offset as i64) + 8;
        let Some(offset) = u64_at(bytes, after_times) else {
            return out;
        };
        let count_at = after_times + i128::from(offset as i64);
        let Some(count) = u64_at(bytes, count_at) else {
            return out;
        };
        for i in 0..count.min(most) {
            match u64_at(bytes, count_at + 8 + 8 * i128::from(i)) {
                Some(value) => out.push(value),
                None => break,
            }
        }
    }
    out.retain(|&r| nested(r).is_some());
    out
}

/// Checks every field of the crate `bytes`: its nested values at most
/// `max_depth` deep and at most `max_values` of them.
pub(crate) fn check(bytes: &[u8], max_depth: usize, max_values: u64) -> Result<(), Refusal> {
    let krate = openusd::usdc::CrateFile::open(Cursor::new(bytes))
        .map_err(|e| Refusal::Unreadable(format!("{e:#}")))?;
    #[derive(Clone, Copy)]
    enum State {
        Open,
        /// (levels including this one, values including this one)
        Done(usize, u64),
    }
    // By value rep: the same rep is the same value, decoded the same way.
    let mut state: HashMap<u64, State> = HashMap::new();
    for field in &krate.fields {
        let root = field.value_rep.0;
        if nested(root).is_none() {
            continue;
        }
        let mut stack = vec![(root, false)];
        while let Some((rep, expanded)) = stack.pop() {
            if !expanded {
                match state.get(&rep) {
                    Some(State::Done(..)) => continue,
                    Some(State::Open) => return Err(Refusal::Deep), // a cycle
                    None => {}
                }
                state.insert(rep, State::Open);
                stack.push((rep, true));
                for child in children(bytes, rep) {
                    match state.get(&child) {
                        Some(State::Open) => return Err(Refusal::Deep),
                        Some(State::Done(..)) => {}
                        None => stack.push((child, false)),
                    }
                }
                continue;
            }
            let (mut depth, mut values) = (1usize, 1u64);
            for child in children(bytes, rep) {
                if let Some(State::Done(d, v)) = state.get(&child) {
                    depth = depth.max(d + 1);
                    values = values.saturating_add(*v);
                }
            }
            if depth > max_depth {
                return Err(Refusal::Deep);
            }
            if values > max_values {
                return Err(Refusal::Many(values));
            }
            state.insert(rep, State::Done(depth, values));
        }
    }
    Ok(())
}
