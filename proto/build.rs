//! Compiles escape/v1/escape.proto with protox (pure Rust: no system protoc) and writes the
//! file descriptor set beside the generated code, for gRPC server reflection.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "escape/v1/escape.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("escape_v1_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    // Without the `grpc` feature: the messages only (no client or server stubs, no tonic).
    let grpc = std::env::var_os("CARGO_FEATURE_GRPC").is_some();
    tonic_prost_build::configure()
        .build_client(grpc)
        .build_server(grpc)
        .bytes(".escape.v1")
        .codec_path("crate::codec::Codec")
        .compile_fds(fds)?;
    Ok(())
}
