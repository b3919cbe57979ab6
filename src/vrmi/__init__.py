"""vrmi: remote medical inspection of a patient's hand in virtual reality."""

__version__ = "0.1.0"
