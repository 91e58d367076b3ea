# Tests of the world model's layer library (common/world_model/): finite-
# difference checks of every backward pass, loop references, shapes and
# determinism across thread counts.
metaadapt_test(world_model_test
  SOURCES architecture_test.cc conv_test.cc dense_test.cc determinism_test.cc lstm_test.cc
          losses_test.cc
  LIBS metaadapt::world_model)

# The assembled models: VAE, MDN-RNN, their training, the shared
# WorldModel (preprocessing, protobuf form, episode states).
metaadapt_test(world_model_models_test
  SOURCES vae_test.cc mdn_rnn_test.cc world_model_test.cc
  LIBS metaadapt::world_model)
