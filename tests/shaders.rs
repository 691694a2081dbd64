//! Every WGSL file, in every storage dtype, parses and validates with naga and translates to
//! SPIR-V (Vulkan), MSL (Metal) and HLSL (DX12): portability checked without those GPUs.

use ardup_gpu::gpu::shaders::{self, INCLUDES, SHADERS};
use ardup_gpu::tensor::DType;

fn translate_all(name: &str, dtype: DType) {
    let module = shaders::validate(name, dtype, "").unwrap_or_else(|e| panic!("{e}"));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .expect("validated above");
    assert!(
        !module.entry_points.is_empty(),
        "{name}.wgsl has no entry points"
    );

    // Override constants are resolved (to their defaults) before the writers run, as wgpu does.
    let (module, info) = naga::back::pipeline_constants::process_overrides(
        &module,
        &info,
        None,
        &naga::back::PipelineConstants::default(),
    )
    .unwrap_or_else(|e| panic!("{name}.wgsl ({dtype:?}) overrides: {e}"));

    naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None)
        .unwrap_or_else(|e| panic!("{name}.wgsl ({dtype:?}) -> SPIR-V: {e}"));

    for ep in &module.entry_points {
        let pipeline = naga::back::msl::PipelineOptions {
            entry_point: Some((ep.stage, ep.name.clone())),
            ..Default::default()
        };
        naga::back::msl::write_string(
            &module,
            &info,
            &naga::back::msl::Options::default(),
            &pipeline,
        )
        .unwrap_or_else(|e| panic!("{name}.wgsl::{} ({dtype:?}) -> MSL: {e}", ep.name));
    }
    let mut hlsl = String::new();
    let options = naga::back::hlsl::Options {
        shader_model: naga::back::hlsl::ShaderModel::V6_2,
        ..Default::default()
    };
    naga::back::hlsl::Writer::new(&mut hlsl, &options, &Default::default())
        .write(&module, &info, None)
        .unwrap_or_else(|e| panic!("{name}.wgsl ({dtype:?}) -> HLSL: {e}"));
}

#[test]
fn every_shader_validates_and_translates_to_spirv_msl_hlsl() {
    assert!(!SHADERS.is_empty());
    for (name, _) in SHADERS {
        for dtype in [DType::F32, DType::F16] {
            translate_all(name, dtype);
        }
    }
}

#[test]
fn broken_shader_error_names_file_and_line() {
    // The registry only holds real files; check the message path on a known-bad instantiation.
    let err = shaders::validate("no_such_family", DType::F32, "main").unwrap_err();
    assert!(err.to_string().contains("no_such_family.wgsl"), "{err}");
}

#[test]
fn every_include_is_spliced_into_some_shader_and_none_is_left() {
    assert!(!INCLUDES.is_empty());
    let texts: Vec<String> = SHADERS
        .iter()
        .map(|(name, _)| shaders::instantiate(name, DType::F32).unwrap_or_else(|e| panic!("{e}")))
        .collect();
    for (include, _) in INCLUDES {
        // Snippets are validated only as part of the files that include them.
        assert!(
            !SHADERS.iter().any(|(n, _)| format!("{n}.wgsl") == *include),
            "{include} is both a shader and a snippet"
        );
        let marker = format!("// ---- shaders/include/{include} ----");
        assert!(
            texts.iter().any(|t| t.contains(&marker)),
            "no shader includes {include}"
        );
    }
    for ((name, _), text) in SHADERS.iter().zip(&texts) {
        assert!(
            !text.lines().any(|l| l.trim_start().starts_with("#include")),
            "{name}.wgsl: an #include line was left in"
        );
        // Each snippet once, even where two includes share one (matmul_common pulls in activation).
        for (include, _) in INCLUDES {
            let marker = format!("// ---- shaders/include/{include} ----");
            assert!(
                text.matches(&marker).count() <= 1,
                "{name}: {include} twice"
            );
        }
    }
}

#[test]
fn includes_keep_line_numbers_and_bad_ones_name_file_and_line() {
    let src = "// one\n#include \"activation.wgsl\"\nfn three() -> f32 { return sigmoid(0.0); }\n";
    let text = shaders::instantiate_source("probe", src, DType::F32).unwrap();
    assert_eq!(
        text.lines().nth(2),
        Some("fn three() -> f32 { return sigmoid(0.0); }")
    );
    naga::front::wgsl::parse_str(&text).unwrap_or_else(|e| panic!("{}", e.emit_to_string(&text)));

    let err = shaders::instantiate_source("probe", "\n\n#include \"nope.wgsl\"\n", DType::F32)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("probe.wgsl") && err.contains("line 3") && err.contains("include/nope.wgsl"),
        "{err}"
    );
    let err = shaders::instantiate_source("probe", "#include nope\n", DType::F32)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("line 1") && err.contains("expected #include \"name.wgsl\""),
        "{err}"
    );
}
