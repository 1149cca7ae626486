// Exact, order-independent sums on the GPU (OpenGL 4.3 has no float atomics). A value is rounded
// to a whole number of quanta (engine/gl.py FixedPointSum chooses the quantum so that no sum can
// overflow) and added as a signed 64-bit integer held in two 32-bit words: atomicAdd on the low word
// returns its old value, from which the carry into the high word follows. Integer addition is
// associative, so the result does not depend on the order the GPU runs the invocations in.
layout(std430, binding = 0) buffer FixedPointCounters { uint counters[]; };  // (low, high) pairs
uniform float quantum;

void add_fixed_point(uint slot, float value) {
    double quanta = roundEven(double(value) / double(quantum));
    double high = floor(quanta / 4294967296.0);
    uint low = uint(quanta - high * 4294967296.0);
    uint old_low = atomicAdd(counters[2u * slot], low);
    uint carry = (old_low + low < old_low) ? 1u : 0u;
    atomicAdd(counters[2u * slot + 1u], uint(int(high)) + carry);
}
