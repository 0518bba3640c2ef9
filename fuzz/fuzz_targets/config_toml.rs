//! A config file (`--config`): any bytes give a config or an error naming what was wrong,
//! never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(c) = escape_config::Config::load_text(Some(("fuzz.toml", text)), &[]) {
        let _ = c.sim();
    }
});
