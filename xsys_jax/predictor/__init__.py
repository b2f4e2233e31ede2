"""The attention predictor (docs/design.md section 7): the Informer-style model, its (window -> future)
training data, its training and offline evaluation, and loading a checkpoint into the pipeline."""
