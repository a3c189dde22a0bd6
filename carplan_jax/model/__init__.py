"""Linen modules of CarPLAN: layers, encoder, moe, decoder, disp_head, carplan."""
