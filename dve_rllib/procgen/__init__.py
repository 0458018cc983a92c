"""ProcGen: the exact env wrappers, the IMPALA CNN-LSTM module, and evaluation on training and unseen levels."""
