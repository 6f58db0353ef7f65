"""parta2.data"""
