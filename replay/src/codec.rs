//! The one transition codec of the replay: an insert's transition checked against the
//! table's layout and the run's bounds and turned into the [`Record`] the table stores
//! ([`validate`], what the server runs on every Insert), and a record's bytes in
//! checkpoints and the write-ahead log ([`encode_record`], [`decode_record`]). The record
//! bytes are built without the `grpc` feature (the table's checkpoints use them); the
//! checks of a wire transition need the `wire` feature (which `grpc` turns on).

#[cfg(feature = "wire")]
use crate::options::FieldBounds;
use crate::table::{Layout, Record, TARGET_LEN};
#[cfg(feature = "wire")]
use escape_proto::v1::{Observation, Rejected, Transition};

/// Checks transition `index` of an insert against the table's layout and the run's bounds;
/// what the table stores of it, or the first field that is wrong.
#[cfg(feature = "wire")]
pub fn validate(
    t: &Transition,
    index: usize,
    layout: Layout,
    bounds: FieldBounds,
) -> Result<Record<'_>, Rejected> {
    let reject = |field: String, reason: String| Rejected { index: index as u32, field, reason };
    let at = |f: &str| format!("transitions[{index}].{f}");
    let obs = |o: &Option<Observation>, name: &str| -> Result<(), Rejected> {
        let o = o.as_ref().ok_or_else(|| reject(at(name), "missing".into()))?;
        if o.lidar_q16.len() != 2 * layout.beams {
            return Err(reject(
                at(&format!("{name}.lidar_q16")),
                format!(
                    "{} bytes, want {} ({} beams x 2)",
                    o.lidar_q16.len(),
                    2 * layout.beams,
                    layout.beams
                ),
            ));
        }
        if o.target.len() != TARGET_LEN {
            return Err(reject(
                at(&format!("{name}.target")),
                format!("{} values, want {TARGET_LEN}", o.target.len()),
            ));
        }
        if let Some(j) = o.target.iter().position(|x| !x.is_finite()) {
            return Err(reject(at(&format!("{name}.target[{j}]")), format!("{} is not finite", o.target[j])));
        }
        if !(0.0..=bounds.target_distance).contains(&o.target[0]) {
            return Err(reject(
                at(&format!("{name}.target[0]")),
                format!(
                    "{} is outside 0..={} (distance / distance_scale within the largest scene)",
                    o.target[0], bounds.target_distance
                ),
            ));
        }
        // cos and sin, with room for rounding.
        if let Some(j) = (1..TARGET_LEN).find(|&j| o.target[j].abs() > 1.0 + 1e-3) {
            return Err(reject(
                at(&format!("{name}.target[{j}]")),
                format!("{} is outside -1..=1 (a cosine or sine)", o.target[j]),
            ));
        }
        if o.mask_q8.len() != layout.actions {
            return Err(reject(
                at(&format!("{name}.mask_q8")),
                format!("{} bytes, want {} (one per action)", o.mask_q8.len(), layout.actions),
            ));
        }
        if let Some(j) = o.mask_q8.iter().position(|&m| m as f32 > crate::wire::MASK_SCALE) {
            return Err(reject(
                at(&format!("{name}.mask_q8[{j}]")),
                format!("{} is above 250 (the fraction 1)", o.mask_q8[j]),
            ));
        }
        Ok(())
    };
    obs(&t.observation, "observation")?;
    obs(&t.next_observation, "next_observation")?;
    let (Some(o), Some(n)) = (t.observation.as_ref(), t.next_observation.as_ref()) else {
        return Err(reject(at("observation"), "missing".into()));
    };
    if t.action as usize >= layout.actions {
        return Err(reject(
            at("action"),
            format!("{} is not an action index (0..{})", t.action, layout.actions),
        ));
    }
    if !t.reward.is_finite() {
        return Err(reject(at("reward"), format!("{} is not finite", t.reward)));
    }
    if t.reward.abs() > bounds.reward {
        return Err(reject(
            at("reward"),
            format!(
                "{} is outside -{b}..={b} (the largest reward one step of this config can give)",
                t.reward,
                b = bounds.reward
            ),
        ));
    }
    if !(t.priority.is_finite() && t.priority >= 0.0) {
        return Err(reject(at("priority"), format!("{} must be finite and >= 0", t.priority)));
    }
    Ok(Record {
        lidar_q16: &o.lidar_q16,
        target: &o.target,
        mask_q8: &o.mask_q8,
        action: t.action as u8,
        reward: t.reward,
        terminated: t.terminated,
        next_lidar_q16: &n.lidar_q16,
        next_target: &n.target,
        next_mask_q8: &n.mask_q8,
        weights_version: t.weights_version,
        priority: t.priority,
    })
}

#[cfg(feature = "wire")]
pub fn describe(l: Layout) -> String {
    format!("{} lidar beams, {TARGET_LEN} target values and {} actions", l.beams, l.actions)
}

/// The layout of a batch whose every transition is shaped for another table than `layout`
/// (another lidar, action set or target encoding): a misconfigured actor, refused as a whole.
/// A batch of mixed shapes is not a layout: its odd transitions are rejected one by one.
#[cfg(feature = "wire")]
pub fn foreign_layout(ts: &[Transition], layout: Layout) -> Option<String> {
    let shape =
        |t: &Transition| t.observation.as_ref().map(|o| (o.lidar_q16.len(), o.target.len(), o.mask_q8.len()));
    let first = shape(ts.first()?)?;
    if first == (2 * layout.beams, TARGET_LEN, layout.actions) || ts.iter().any(|t| shape(t) != Some(first)) {
        return None;
    }
    Some(format!("{} lidar beams, {} target values and {} actions", first.0 / 2, first.1, first.2))
}

/// Bytes of one record in checkpoints and the write-ahead log.
pub fn record_size(layout: Layout) -> usize {
    2 * (2 * layout.beams + 4 * TARGET_LEN + layout.actions) + 1 + 4 + 1 + 8 + 4
}

/// One record, little-endian: lidar, next lidar (u16 each), target and next target (f32),
/// mask and next mask (u8), action (u8), reward (f32), terminated (u8), weights version
/// (u64), priority (f32).
pub fn encode_record(r: &Record, buf: &mut Vec<u8>) {
    buf.extend_from_slice(r.lidar_q16);
    buf.extend_from_slice(r.next_lidar_q16);
    for x in r.target.iter().chain(r.next_target) {
        buf.extend_from_slice(&x.to_le_bytes());
    }
    buf.extend_from_slice(r.mask_q8);
    buf.extend_from_slice(r.next_mask_q8);
    buf.push(r.action);
    buf.extend_from_slice(&r.reward.to_le_bytes());
    buf.push(r.terminated as u8);
    buf.extend_from_slice(&r.weights_version.to_le_bytes());
    buf.extend_from_slice(&r.priority.to_le_bytes());
}

/// Decodes one record of [`record_size`] bytes and hands it to `f`.
pub fn decode_record(buf: &[u8], layout: Layout, f: impl FnOnce(&Record)) {
    let (b, a) = (layout.beams, layout.actions);
    let mut at = 0;
    let mut take = |len: usize| {
        let s = &buf[at..at + len];
        at += len;
        s
    };
    let lidar = take(2 * b);
    let next_lidar = take(2 * b);
    let targets: Vec<f32> = take(8 * TARGET_LEN)
        .chunks_exact(4)
        .map(|c| c.first_chunk::<4>().map_or(0.0, |b| f32::from_le_bytes(*b)))
        .collect();
    let mask = take(a);
    let next_mask = take(a);
    let action = take(1)[0];
    // The record's layout fixes every field's width: the chunks below always fit.
    let reward = take(4).first_chunk::<4>().map_or(0.0, |b| f32::from_le_bytes(*b));
    let terminated = take(1)[0] != 0;
    let version = take(8).first_chunk::<8>().map_or(0, |b| u64::from_le_bytes(*b));
    let priority = take(4).first_chunk::<4>().map_or(0.0, |b| f32::from_le_bytes(*b));
    f(&Record {
        lidar_q16: lidar,
        target: &targets[..TARGET_LEN],
        mask_q8: mask,
        action,
        reward,
        terminated,
        next_lidar_q16: next_lidar,
        next_target: &targets[TARGET_LEN..],
        next_mask_q8: next_mask,
        weights_version: version,
        priority,
    });
}
