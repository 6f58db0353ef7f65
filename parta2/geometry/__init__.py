"""parta2.geometry"""
