//! Every WGSL file in shaders/ parses and validates with naga, without a GPU (a shared prelude
//! as part of the shaders that start with it), and the shader table lists exactly the files
//! that exist. Files that need no optional feature validate with no optional capability,
//! which proves the fallback paths build everywhere.

use std::collections::BTreeSet;

use aegis::gpu::Shader;
use naga::valid::{Capabilities, ValidationFlags, Validator};

fn capabilities(shader: Shader) -> Capabilities {
    let n = shader.needs();
    let mut c = Capabilities::empty();
    if n.subgroups {
        c |= Capabilities::SUBGROUP;
    }
    if n.f32_atomics {
        c |= Capabilities::SHADER_FLOAT32_ATOMIC;
    }
    if n.f16 {
        c |= Capabilities::SHADER_FLOAT16;
    }
    c
}

#[test]
fn every_shader_parses_and_validates() {
    for &shader in Shader::ALL {
        let module = naga::front::wgsl::parse_str(shader.source())
            .unwrap_or_else(|e| panic!("{}: {}", shader.file(), e.emit_to_string(shader.source())));
        Validator::new(ValidationFlags::all(), capabilities(shader))
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}: {}", shader.file(), e.emit_to_string(shader.source())));
        assert!(
            !module.entry_points.is_empty(),
            "{} has no entry point",
            shader.file()
        );
    }
}

#[test]
fn the_table_lists_every_file_in_shaders() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    let on_disk: BTreeSet<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".wgsl"))
        .collect();
    // A shader's files: its shared prelude, if any, then its own file.
    let files = |s: Shader| s.prelude().into_iter().chain([s.file()]);
    let listed: BTreeSet<String> = Shader::ALL
        .iter()
        .flat_map(|&s| files(s))
        .map(String::from)
        .collect();
    assert_eq!(on_disk, listed);
    for &s in Shader::ALL {
        let disk: String = files(s)
            .map(|f| std::fs::read_to_string(format!("{dir}/{f}")).unwrap())
            .collect();
        assert_eq!(
            disk,
            s.source(),
            "{} differs from the embedded copy",
            s.file()
        );
    }
}

#[test]
fn feature_shaders_need_their_feature() {
    // A shader marked as needing a feature must fail without it, or the mark is wrong.
    for &shader in Shader::ALL {
        if capabilities(shader).is_empty() {
            continue;
        }
        let module = naga::front::wgsl::parse_str(shader.source());
        let ok = module.is_ok_and(|m| {
            Validator::new(ValidationFlags::all(), Capabilities::empty())
                .validate(&m)
                .is_ok()
        });
        assert!(
            !ok,
            "{} validates without its optional feature",
            shader.file()
        );
    }
}

include!("../examples/matmul_loads/source.rs");

/// The shader of examples/matmul_loads/, which lives beside it rather than in shaders/: without
/// its int64 part (an adapter without 64-bit integers) and with it.
#[test]
fn the_load_probe_example_shaders_validate() {
    for (int64, caps) in [
        (false, Capabilities::SUBGROUP),
        (true, Capabilities::SUBGROUP | Capabilities::SHADER_INT64),
    ] {
        let source = matmul_loads_source(int64);
        let module = naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("matmul_loads: {}", e.emit_to_string(&source)));
        Validator::new(ValidationFlags::all(), caps)
            .validate(&module)
            .unwrap_or_else(|e| panic!("matmul_loads: {}", e.emit_to_string(&source)));
    }
}
