"""reeffield's shipped default models (ONNX) and their manifest; see manifest.json."""
