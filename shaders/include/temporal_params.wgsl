// The temporal conv's uniform, shared by conv.wgsl's `temporal` and temporal_sg.wgsl's
// `temporal_mm` (one Rust struct, `TParams` in src/ops/conv/temporal.rs).
struct TParams {
    b: u32,
    f: u32,
    cin: u32,
    cout: u32,
    hw: u32,
    kt: u32,
    pad: u32,
    hw_tiles: u32,
    co_tiles: u32,
    tiles: u32,
    x_off: u32,
    y_off: u32,
    res_off: u32,
    clip0: u32,   // this dispatch's first clip in the whole batch (bias rows)
    cout4: u32,
    bias_per_clip: u32,
}
