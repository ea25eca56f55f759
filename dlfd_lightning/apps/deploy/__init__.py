"""Deployment: the streaming policy (torch and ONNX), the measurements it steps on, the ONNX export."""
