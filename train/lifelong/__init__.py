"""Lifelong stage trainers: Sequential, ER (raw replay), MLR (latent replay), MLR+IFA, Multitask."""
