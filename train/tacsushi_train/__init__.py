"""TacSushi reference trainer: dataset in, trained policy out, exported as a model package.

Modules: `spec` (the preprocessing the server also runs), `data` (dataset rows to
examples), `model` (the policy split at the four graph boundaries), `train` (the paper's
loss), `export` (checkpoint to package), `parity` (server against torch).
"""
