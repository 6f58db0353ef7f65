"""parta2.sparse"""
