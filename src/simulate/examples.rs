//! Example files built into the binary, so the commands that use them (`svdeblur demo`,
//! `svdeblur bench accuracy`, the simulated fixtures) run from any directory: paths under
//! `examples/` and their bytes.

use std::path::Path;

use crate::{Error, Result};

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

/// `examples/scenes/accuracy/natural.toml`: a reference scene of `svdeblur bench accuracy`.
pub const ACCURACY_NATURAL_SCENE: (&str, &[u8]) = (
    "scenes/accuracy/natural.toml",
    include_bytes!("../../examples/scenes/accuracy/natural.toml"),
);

/// `examples/scenes/accuracy/starfield.toml`: a reference scene of `svdeblur bench accuracy`.
pub const ACCURACY_STARFIELD_SCENE: (&str, &[u8]) = (
    "scenes/accuracy/starfield.toml",
    include_bytes!("../../examples/scenes/accuracy/starfield.toml"),
);

/// `examples/scenes/accuracy/rotation.toml`: a reference scene of `svdeblur bench accuracy`
/// (a fast roll and zoom, the PSF changing strongly across the frame).
pub const ACCURACY_ROTATION_SCENE: (&str, &[u8]) = (
    "scenes/accuracy/rotation.toml",
    include_bytes!("../../examples/scenes/accuracy/rotation.toml"),
);

/// Writes built-in `files` (paths under `examples/`) under `dir`, keeping their folders, so
/// the relative paths inside a scene resolve as they do in the repository.
pub fn write_files(files: &[(&str, &[u8])], dir: &Path) -> Result<()> {
    for (name, bytes) in files {
        let path = dir.join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .map_err(|e| Error::io(format!("creating {}", parent.display()), e))?;
        }
        std::fs::write(&path, bytes)
            .map_err(|e| Error::io(format!("writing {}", path.display()), e))?;
    }
    Ok(())
}
