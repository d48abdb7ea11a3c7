"""Export a trained model to the serving format: encoder.onnx, volume.onnx, renderer.pt, manifest.json."""
