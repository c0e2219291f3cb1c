// The WGSL of the matmul_loads example (main.rs), shared by `include!` with tests/shaders.rs,
// which validates it: the production kernel's accumulate(), taken from
// shaders/matmul_subgroup.wgsl so that the probe's tiles cannot drift from it, then
// matmul_loads.wgsl, then, where the adapter has 64-bit integers, matmul_loads_int64.wgsl.

/// The probe's shader source, with or without its 64-bit-integer part.
fn matmul_loads_source(int64: bool) -> String {
    let production = include_str!("../../shaders/matmul_subgroup.wgsl");
    let start = production
        .find("fn accumulate(")
        .expect("shaders/matmul_subgroup.wgsl defines accumulate()");
    let len = production[start..]
        .find("\n}\n")
        .expect("accumulate() ends with a closing brace at the start of a line")
        + 3;
    let mut source = format!(
        "{}\n{}",
        &production[start..start + len],
        include_str!("matmul_loads.wgsl")
    );
    if int64 {
        source.push('\n');
        source.push_str(include_str!("matmul_loads_int64.wgsl"));
    }
    source
}
