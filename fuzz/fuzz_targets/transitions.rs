//! Transitions on the wire, both ways: an insert batch as the replay validates it, and a
//! sample batch as the learner decodes it. Any bytes give a result or an error, never a panic.
#![no_main]
use escape_proto::v1::{InsertRequest, SampleBatch};
use escape_replay::FieldBounds;
use escape_replay::codec::validate;
use escape_replay::table::Layout;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let layout = Layout { beams: 500, actions: 42 };
    if let Ok(req) = InsertRequest::decode(data) {
        for (i, t) in req.transitions.iter().enumerate() {
            let _ = validate(t, i, layout, FieldBounds { reward: 6.25, target_distance: 30.0 });
        }
    }
    if let Ok(b) = SampleBatch::decode(data)
        && let Ok(batch) = escape_replay::wire::batch(&b, layout.beams, layout.actions)
    {
        assert_eq!(batch.lidar.len(), batch.size * layout.beams);
    }
});
