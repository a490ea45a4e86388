"""Learning: datasets, cascade-LSTM models (OCasLSTM, PCasLSTM), training, evaluation, ONNX export.

The only package of fusiond that imports torch.
"""
