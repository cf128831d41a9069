//! Generates the sea.v1 client stubs from the server's proto/ (protox: no system protoc).
//! A packaged crate carries its own copy in `proto/`; in the repository it reads `../../proto`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = ["proto", "../../proto"]
        .into_iter()
        .find(|r| {
            std::path::Path::new(r)
                .join("sea/v1/affordance.proto")
                .exists()
        })
        .ok_or("proto/sea/v1/affordance.proto not found")?;
    println!("cargo:rerun-if-changed={root}/sea/v1/affordance.proto");
    let fds = protox::compile(["sea/v1/affordance.proto"], [root])?;
    tonic_prost_build::configure()
        .build_server(false)
        // The image bytes as `Bytes`: a retried call re-sends the frame without copying it.
        .bytes(".sea.v1.PredictRequest.image")
        .bytes(".sea.v1.RawImage.data")
        .compile_fds(fds)?;
    Ok(())
}
