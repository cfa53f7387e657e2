//! PyTorch `.pth` (zip + pickle) state-dict reader.
