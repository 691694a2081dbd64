// The unary activations, shared by elementwise (`unary`) and the fused epilogues of matmul and
// conv, so fused and unfused ops compute the same formulas. Codes are those of
// `ops::elementwise::UnaryKind::code`. Math is f32.

const UN_IDENTITY: u32 = 0u;
const UN_SILU: u32 = 1u;
const UN_GELU_ERF: u32 = 2u;
const UN_GELU_TANH: u32 = 3u;
const UN_QUICK_GELU: u32 = 4u;
const UN_AFFINE: u32 = 5u; // alpha * x + beta
const UN_RELU: u32 = 6u;
const UN_SIGMOID: u32 = 7u;

// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7), since WGSL has no erf builtin.
fn erf_approx(x: f32) -> f32 {
    let s = sign(x);
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * exp(-a * a);
    return s * y;
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// Activation `code` of x; `alpha` and `beta` are only read by UN_AFFINE. Callers pass an override
// constant as `code`, so the switch folds away when the pipeline is specialised.
fn unary_act(code: u32, x: f32, alpha: f32, beta: f32) -> f32 {
    switch code {
        case UN_SILU: { return x * sigmoid(x); }
        case UN_GELU_ERF: { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
        case UN_GELU_TANH: {
            let inner = 0.79788456080286536 * (x + 0.044715 * x * x * x);
            // tanh via exp, clamped so large |inner| does not overflow to NaN.
            let c = clamp(inner, -15.0, 15.0);
            let e = exp(2.0 * c);
            return 0.5 * x * (1.0 + (e - 1.0) / (e + 1.0));
        }
        case UN_QUICK_GELU: { return x * sigmoid(1.702 * x); }
        case UN_AFFINE: { return alpha * x + beta; }
        case UN_RELU: { return max(x, 0.0); }
        case UN_SIGMOID: { return sigmoid(x); }
        default: { return x; }
    }
}
