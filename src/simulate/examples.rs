//! Example files built into the binary, so the commands that use them (`svdeblur demo`, the
//! simulated fixtures) run from any directory: paths under `examples/` and their bytes.

/// `examples/scenes/natural_image.toml`: the demo's scene.
pub const NATURAL_IMAGE_SCENE: (&str, &[u8]) = (
    "scenes/natural_image.toml",
    include_bytes!("../../examples/scenes/natural_image.toml"),
);

/// `examples/images/astronaut_gray.png`: the 512 x 512 gray natural image the scenes blur.
pub const ASTRONAUT_GRAY: (&str, &[u8]) = (
    "images/astronaut_gray.png",
    include_bytes!("../../examples/images/astronaut_gray.png"),
);
