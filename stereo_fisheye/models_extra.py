"""Further registry entries (decentring variant of kannala_brandt, pinhole + Brown comparison model).

Imported at the end of models.py so that its entries are registered with the built-in ones.
"""
