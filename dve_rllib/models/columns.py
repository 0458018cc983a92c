"""Keys of the DVE module's train forward pass that the learners and analyses read.

RLlib's own keys are in ``ray.rllib.core.columns.Columns``; these are the
DVE additions. Plain Python, so the module and the learner (and tests) can
share them without importing each other.
"""


class DVEColumns:
    """Extra keys of ``_forward_train``'s output ([B, T, N_b] with an LSTM, [B, N_b] without)."""

    #: Attention over the value hypotheses, softmax over the last axis (ones for N_b = 1).
    ALPHA = "dve_alpha"
    #: The N_b value hypotheses mu_i.
    MU = "dve_mu"
