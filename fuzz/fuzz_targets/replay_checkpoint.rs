//! A replay checkpoint read back (`escape replay` on restart): any bytes are restored or
//! refused, never a panic, never an allocation the file's own size cannot back.
#![no_main]
use escape_replay::table::{Layout, Sampler, Table};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let layout = Layout { beams: 8, actions: 4 };
    let mut r = data;
    if let Ok((t, _)) = Table::read_from(&mut r, layout, 64, Sampler::Uniform) {
        assert!(t.len() <= 64);
    }
});
