"""Shipped ONNX detector weights, their model card, and the code that trains and exports them."""
