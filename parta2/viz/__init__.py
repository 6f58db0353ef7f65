"""parta2.viz"""
