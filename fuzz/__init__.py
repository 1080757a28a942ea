"""Fuzzing insreplay's log readers: seed logs, mutations, and a long-run harness.

``python -m fuzz --reader tlog --inputs 10000`` (README, "Fuzzing"). Not installed with the
package: run from a clone.
"""
