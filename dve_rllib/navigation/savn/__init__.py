"""SAVN (Wortsman et al. 2019): its module, adaptation state, algorithm and published weights."""
