"""parta2.eval"""
