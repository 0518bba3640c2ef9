//! A LaserScan from any lidar (`escape serve`'s Act): any fields give the simulator's beams,
//! finite and in [0, 1] (and the mask's conservative ranges within [0, range_max]), or an
//! error naming the field; never a panic.
#![no_main]
use escape_sim::laserscan::{BlindRule, LaserScan, read, resample};
use libfuzzer_sys::fuzz_target;

fn f32_at(d: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([d[i], d[i + 1], d[i + 2], d[i + 3]])
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 20 {
        return;
    }
    let beams = 1 + u16::from_le_bytes([data[0], data[1]]) as usize % 2048;
    let range_max = f32_at(data, 2).abs().clamp(0.1, 1e6);
    let ranges: Vec<f32> = data[22.min(data.len())..].chunks_exact(4).map(|c| f32_at(c, 0)).collect();
    let scan = LaserScan {
        angle_min: f32_at(data, 6),
        angle_max: 0.0,
        angle_increment: f32_at(data, 10),
        range_min: f32_at(data, 14),
        range_max: if data.len() >= 22 { f32_at(data, 18) } else { 10.0 },
        ranges: &ranges,
    };
    if let Ok(out) = resample(&scan, beams, range_max) {
        assert_eq!(out.len(), beams);
        assert!(out.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)), "{out:?}");
    }
    // Both views of the scan, and the blind rule: finite, the mask's ranges within
    // [0, range_max], the counts consistent; never a panic.
    if let Ok(r) = read(&scan, beams, range_max, 0.26) {
        assert_eq!((r.network.len(), r.mask.len()), (beams, beams));
        assert!(r.mask.iter().all(|x| x.is_finite() && (0.0..=range_max).contains(x)), "{:?}", r.mask);
        assert!(r.valid <= r.readings && r.readings == ranges.len());
        let _ = r.blind(&BlindRule::default());
    }
});
